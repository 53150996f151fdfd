"""HDF5 compression filters for camera frames, beyond HDF5's built-in ones.

``"lzf"`` is built into h5py. ``"blosc"`` is the Blosc meta-compressor with its LZ4 codec and
byte shuffle, registered with HDF5 by the ``hdf5plugin`` package (filter id 32001, the one
every Blosc-aware HDF5 reader uses). On the 2-core AMD test machine it compresses a rendered
1280 x 1024 frame in 0.55 ms against LZF's 2.8 ms, to about half LZF's size
(``benchmarks/RESULTS.md``, capture section).

Any program that reads a Blosc-compressed session needs the filter registered: in Python,
``import hdf5plugin`` before opening the file (kinelab does it wherever it opens a session);
HDF5 tools find it through ``HDF5_PLUGIN_PATH=$(python -c "import hdf5plugin;
print(hdf5plugin.PLUGIN_PATH)")``.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

from lab.errors import DependencyError

log = logging.getLogger(__name__)

#: Frame compressions a recording can use (``None``: raw pixels).
FRAME_COMPRESSIONS = (None, "lzf", "blosc")
#: Blosc settings for frames: LZ4 at level 5 with byte shuffle.
BLOSC_CODEC, BLOSC_LEVEL = "lz4", 5


@functools.cache
def register_filters() -> bool:
    """Make the ``hdf5plugin`` filters (Blosc among them) known to HDF5 in this process.

    Returns
    -------
    bool
        Whether ``hdf5plugin`` is installed (without it only HDF5's own filters are there).
    """
    try:
        import hdf5plugin  # noqa: F401  (registers its filters with HDF5 when imported)
    except ImportError:
        log.debug("hdf5plugin is not installed: Blosc-compressed frames cannot be read or written")
        return False
    return True


def frame_filter(compression: str | None) -> dict[str, Any]:
    """Keyword arguments of ``h5py.Group.create_dataset`` for one compression of frames.

    Raises
    ------
    ValueError
        If ``compression`` is not one of :data:`FRAME_COMPRESSIONS`.
    DependencyError
        For ``"blosc"`` without the ``hdf5plugin`` package.
    """
    if compression not in FRAME_COMPRESSIONS:
        raise ValueError(f"frame compression must be one of {FRAME_COMPRESSIONS}, got {compression!r}")
    if compression != "blosc":
        return {"compression": compression}
    if not register_filters():
        raise DependencyError("frame compression 'blosc' needs the hdf5plugin package: "
                              "pip install hdf5plugin (kinelab installs it by default)")
    import hdf5plugin

    return dict(hdf5plugin.Blosc(cname=BLOSC_CODEC, clevel=BLOSC_LEVEL, shuffle=hdf5plugin.Blosc.SHUFFLE))
