"""What this machine offers kinelab: versions of the core stack and optional peers.

Used by ``lab info``; nothing here runs at import time.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import platform
import shutil
from dataclasses import dataclass, field

from lab import __version__


@dataclass(frozen=True)
class Component:
    """One library, tool or device peer and whether it was found.

    Attributes
    ----------
    name
        What users call it (``"torch"``, ``"Aravis (gi)"``).
    found
        Whether it is importable / on ``PATH``.
    version
        Its version string, or ``""`` when missing.
    optional
        True for extras and peers kinelab works without.
    note
        How to get it, or a detail such as the HDF5 library version.
    """

    name: str
    found: bool
    version: str
    optional: bool
    note: str = ""


@dataclass(frozen=True)
class EnvironmentReport:
    """The components found, in display order."""

    kinelab: str
    items: list[Component] = field(default_factory=list)

    def get(self, name: str) -> Component:
        """The component called ``name`` (KeyError if it is not reported)."""
        for item in self.items:
            if item.name == name:
                return item
        raise KeyError(name)


def _distribution_version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _core(name: str, dist: str, detail=None) -> Component:
    ver = _distribution_version(dist)
    note = ""
    if ver is not None and detail is not None:
        try:
            note = detail()
        except Exception as exc:  # a broken install is worth reporting, not crashing on
            note = f"import failed: {exc}"
    return Component(name, ver is not None, ver or "", optional=False, note=note)


def _torch_detail() -> str:
    import torch

    return f"threads={torch.get_num_threads()}, cuda={'yes' if torch.cuda.is_available() else 'no'}"


def _h5py_detail() -> str:
    import h5py

    return f"HDF5 {h5py.version.hdf5_version}"


def _ort_detail() -> str:
    import onnxruntime

    return "providers: " + ", ".join(onnxruntime.get_available_providers())


def _cv_detail() -> str:
    import cv2

    return f"cv2 {cv2.__version__}, aruco={'yes' if hasattr(cv2, 'aruco') else 'no'}"


def _aravis() -> Component:
    try:
        gi = importlib.import_module("gi")
        gi.require_version("Aravis", "0.8")
        aravis = importlib.import_module("gi.repository.Aravis")
        ver = f"{aravis.get_major_version()}.{aravis.get_minor_version()}.{aravis.get_micro_version()}"
        return Component("Aravis (gi)", True, ver, optional=True, note="pip install 'kinelab[aravis]'")
    except (ImportError, ValueError, AttributeError) as exc:
        return Component("Aravis (gi)", False, "", optional=True,
                         note=f"apt-get install gir1.2-aravis-0.8; pip install 'kinelab[aravis]' ({exc})")


def _optional_module(name: str, dist: str, extra: str) -> Component:
    ver = _distribution_version(dist)
    return Component(name, ver is not None, ver or "", optional=True,
                     note=f"pip install 'kinelab[{extra}]'")


def _tool(name: str, executable: str, hint: str) -> Component:
    path = shutil.which(executable)
    return Component(name, path is not None, "on PATH" if path else "", optional=True,
                     note=path or hint)


def collect_environment() -> EnvironmentReport:
    """Probe the core stack and the optional peers.

    Returns
    -------
    EnvironmentReport
        One :class:`Component` per library or tool, core ones first.
    """
    items = [
        Component("python", True, platform.python_version(), optional=False,
                  note=f"{platform.system()} {platform.machine()}"),
        _core("numpy", "numpy"),
        _core("scipy", "scipy"),
        _core("torch", "torch", _torch_detail),
        _core("opencv", "opencv-python-headless", _cv_detail),
        _core("onnxruntime", "onnxruntime", _ort_detail),
        _core("h5py", "h5py", _h5py_detail),
        _core("hdf5plugin", "hdf5plugin"),
        _core("pydantic", "pydantic"),
        _core("typer", "typer"),
        _core("rich", "rich"),
        _core("pyserial", "pyserial"),
        _core("pyusb", "pyusb"),
        _aravis(),
        _optional_module("pypylon", "pypylon", "basler"),
        _optional_module("pynwb", "pynwb", "nwb"),
        _optional_module("ndx-pose", "ndx-pose", "nwb"),
        _tool("arv-fake-gv-camera", "arv-fake-gv-camera-0.8", "apt-get install aravis-tools"),
        _tool("ffmpeg", "ffmpeg", "apt-get install ffmpeg"),
        _tool("arm-none-eabi-gcc", "arm-none-eabi-gcc", "apt-get install gcc-arm-none-eabi"),
    ]
    return EnvironmentReport(kinelab=__version__, items=items)
