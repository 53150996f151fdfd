"""``lab calibrate export`` / ``import``: calibrations to and from the files other tools use
(Anipose ``calibration.toml``, OpenCV FileStorage YAML/XML/JSON, ACM/calibcam ``.npy``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from lab.errors import InputDataError, RunExistsError
from lab.rig import parse_rig
from lab.session import Session, check_run_name
from recon.camera import CameraSet
from recon.session_io import read_calibration, write_calibration

log = logging.getLogger(__name__)

FORMATS = ("anipose", "opencv", "acm")


def export_calibration(session_path: str | os.PathLike[str], file_format: str, out: str | os.PathLike[str], *,
                       calibration_run: str | None = None, square_mm: float | None = None,
                       overwrite: bool = False) -> list[Path]:
    """Write a stored calibration run in ``file_format``; returns the files written.

    ``out`` is a file for anipose / opencv (its suffix picks YAML, XML or JSON) and a folder for
    acm (``multicalibration.npy`` and ``origin_coord.npy``; ``square_mm`` defaults to the
    rig's board square).
    """
    path, out = Path(session_path), Path(out)
    if file_format not in FORMATS:
        raise InputDataError(f"unknown calibration format {file_format!r}; expected one of {list(FORMATS)}")
    with Session.open(path) as session:
        cameras = read_calibration(session, calibration_run)
        rig_text = session.rig_toml
    targets = [out / "multicalibration.npy", out / "origin_coord.npy"] if file_format == "acm" else [out]
    existing = [str(t) for t in targets if t.exists()]
    if existing and not overwrite:
        raise InputDataError(f"{', '.join(existing)} already exist(s); pass --overwrite to replace")
    if file_format == "anipose":
        from recon.formats.anipose import write_anipose_calibration

        write_anipose_calibration(out, cameras)
    elif file_format == "opencv":
        from recon.formats.opencv_yaml import write_opencv_calibration

        if out.suffix.lower() not in (".yaml", ".yml", ".xml", ".json"):
            raise InputDataError(f"--out '{out}': expected a .yaml, .yml, .xml or .json file name")
        write_opencv_calibration(out, cameras)
    else:
        from recon.formats.acm_export import write_acm_calibration

        if square_mm is None:
            if rig_text is None:
                raise InputDataError(f"session '{path}' stores no rig; give --square-mm")
            square_mm = parse_rig(rig_text, source=f"{path}:/rig").calibration_board.square_mm
        out.mkdir(parents=True, exist_ok=True)
        write_acm_calibration(targets[0], targets[1], cameras, square_mm=square_mm)
    log.info("exported %d cameras as %s to %s", len(cameras), file_format, out)
    return targets


def import_calibration(session_path: str | os.PathLike[str], file_format: str, file: str | os.PathLike[str], *,
                       name: str | None = None, overwrite: bool = False) -> tuple[str, CameraSet]:
    """Store an Anipose or OpenCV calibration file as ``/calibration/<name>`` (default: the format)."""
    path, file = Path(session_path), Path(file)
    if file_format == "anipose":
        from recon.formats.anipose import read_anipose_calibration

        cameras = read_anipose_calibration(file)
    elif file_format == "opencv":
        from recon.formats.opencv_yaml import read_opencv_calibration

        cameras = read_opencv_calibration(file)
    else:
        raise InputDataError(f"cannot import format {file_format!r} here; expected anipose or opencv "
                             "(ACM calibrations: `lab import acm`)")
    name = name or file_format
    check_run_name(name, kind="calibration", file=path)
    with Session.open(path, "r+") as session:
        if name in session.runs("calibration") and not overwrite:
            raise RunExistsError(f"session '{path}' already has a calibration run '{name}'; pass --overwrite "
                                 "or --name")
        if session.rig_toml is not None:
            rig_names = [c.name for c in parse_rig(session.rig_toml, source=f"{path}:/rig").cameras]
            unknown = [n for n in cameras.names if n not in rig_names]
            if unknown:
                raise InputDataError(f"{file}: cameras {unknown} are not cameras of the session's rig "
                                     f"{rig_names}; rename them in the file to match")
        with session.step("calibrate import", {"file": str(file), "format": file_format, "name": name}) as step:
            run = write_calibration(session, name, cameras, source=f"{file_format}:{file}", overwrite=overwrite)
            step.add_output(run)
    return run, cameras
