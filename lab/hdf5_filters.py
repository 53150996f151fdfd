"""HDF5 compression filters for camera frames, beyond HDF5's built-in ones.

``"lzf"`` is built into h5py. ``"blosc"`` is the Blosc meta-compressor with its LZ4 codec and
byte shuffle, registered with HDF5 by the ``hdf5plugin`` package (filter id 32001, the one
every Blosc-aware HDF5 reader uses). On the 2-core AMD test machine the frame writer stores
rendered 1280 x 1024 frames about 4x faster with it than with LZF, into a file about 1.7x
smaller (``benchmarks/RESULTS.md``, capture section).

Any program that reads a Blosc-compressed session needs the filter registered: in Python,
``import hdf5plugin`` before reading (kinelab checks and registers it with
:func:`require_filters` before it reads a filtered dataset, and before writing or copying frames);
HDF5 tools find it through ``HDF5_PLUGIN_PATH=$(python -c "import hdf5plugin;
print(hdf5plugin.PLUGIN_PATH)")``.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import h5py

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

    Parameters
    ----------
    compression
        One of :data:`FRAME_COMPRESSIONS`.

    Returns
    -------
    dict
        ``compression`` (and ``compression_opts``) for ``create_dataset``.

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


def require_filters(dataset: h5py.Dataset, file: str) -> None:
    """Check that HDF5 can decode every filter of ``dataset`` before it is read.

    Parameters
    ----------
    dataset
        An open dataset.
    file
        The file's path, for the message.

    Raises
    ------
    DependencyError
        If a filter (e.g. Blosc, id 32001) is not available even after :func:`register_filters`.
    """
    plist = dataset.id.get_create_plist()
    for index in range(plist.get_nfilters()):
        code, _flags, _values, name = plist.get_filter(index)
        if h5py.h5z.filter_avail(code) or (register_filters() and h5py.h5z.filter_avail(code)):
            continue
        label = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
        raise DependencyError(f"'{file}': dataset '{dataset.name}' is compressed with HDF5 filter {code} "
                              f"({label}), which this installation cannot decode: pip install hdf5plugin")
