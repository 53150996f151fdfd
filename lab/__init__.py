"""kinelab foundation: errors, rig files, the HDF5 session store, provenance and the CLI.

Importing this package has no side effects: no logging configuration, no file access.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kinelab")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
