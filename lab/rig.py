"""Rig files: the TOML description of cameras, sync device, IMUs, storage, board and animal.

A rig file is written by a human and read by every stage, so this module is strict and
talkative: unknown keys, wrong types, out-of-range values and inconsistent combinations are
all rejected, and every problem in a file is reported at once, one per line, as
``<file>: <key path>: <what was expected>, got <value>``.

Units in rig files (for humans): lengths in mm, times in us (exposure, pulse width) or ns
(jitter), rates in Hz, gains in dB, angular ranges in degrees per second, accelerations in g.

Use :func:`load_rig` for a file and :func:`parse_rig` for TOML text (e.g. the verbatim copy
stored in a session's ``/rig/rig_toml``). Both return a frozen :class:`Rig`.

Sections: ``[rig]``, ``[[cameras]]`` (with ``[cameras.sim]`` for simulated cameras),
``[sync]``, ``[[imus]]`` (optional), ``[storage]`` (optional), ``[calibration_board]``,
``[animal]``, ``[arena]`` (optional); each is documented on its model class below.
"""

from __future__ import annotations

import importlib.resources
import logging
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, Strict, model_validator

from lab.errors import RigFileError
from lab.validation import (
    Problems,
    format_number,
    parse_toml_model,
    raise_problems,
    show_value,
    suggest,
)

log = logging.getLogger(__name__)

__all__ = [
    "ARUCO_DICTIONARIES", "BYTES_PER_PIXEL", "SPECIES_WEIGHT_RANGE_G", "Animal", "Arena",
    "CalibrationBoard", "Camera", "Imu", "Rig", "RigInfo", "SimCamera", "Storage", "Sync",
    "builtin_skeleton_names", "load_rig", "parse_rig",
]

# Strict scalars: TOML is typed, so "100" is not a number and true is not 1.
_Int = Annotated[int, Strict()]
_Float = Annotated[float, Strict()]  # strict float still accepts TOML integers
_Bool = Annotated[bool, Strict()]
_Str = Annotated[str, Strict()]
_Name = Annotated[str, Strict(), Field(min_length=1)]
#: Names that become HDF5 group and file names: no '/', no leading '.', no spaces.
_Ident = Annotated[str, Strict(), Field(min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")]
_Vec3 = tuple[_Float, _Float, _Float]

PixelFormat = Literal["Mono8", "Mono10", "Mono12", "Mono16", "BayerRG8", "RGB8"]
TriggerLine = Literal["Line0", "Line1", "Line2", "Line3", "Software", "FreeRun"]

#: Bytes per pixel as stored by the recorder: Mono10/12 are unpacked into 16-bit containers.
BYTES_PER_PIXEL: dict[str, int] = {
    "Mono8": 1, "Mono10": 2, "Mono12": 2, "Mono16": 2, "BayerRG8": 1, "RGB8": 3,
}

#: OpenCV's predefined ArUco dictionaries (cv2.aruco.DICT_*) and how many markers each has.
ARUCO_DICTIONARIES: dict[str, int] = {
    **{f"DICT_{n}X{n}_{size}": size for n in (4, 5, 6, 7) for size in (50, 100, 250, 1000)},
    "DICT_ARUCO_ORIGINAL": 1024, "DICT_ARUCO_MIP_36h12": 250,
    "DICT_APRILTAG_16h5": 30, "DICT_APRILTAG_25h9": 35,
    "DICT_APRILTAG_36h10": 2320, "DICT_APRILTAG_36h11": 587,
}

#: Plausible body weights (g) per species, inclusive; outside them a typo is likelier.
SPECIES_WEIGHT_RANGE_G: dict[str, tuple[float, float]] = {
    "rat": (20.0, 1200.0), "mouse": (5.0, 100.0)}

_BUILTIN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
_PORT = re.compile(r"^(auto|/.+|COM[0-9]+)$")
_SKELETON_PACKAGE = "recon.skeletons"
_MAX_IMAGE_SIDE_PX = 16384


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RigInfo(_Model):
    """The ``[rig]`` table: ``name`` (non-empty, shown in reports) and a free ``description``."""

    name: _Name
    description: _Str | None = None


class SimCamera(_Model):
    """The ``[cameras.sim]`` table: the true geometry of a simulated camera.

    Pose convention: the camera sits at ``position_mm`` in the arena frame (z up) and its
    optical axis points at ``look_at_mm``; the image x axis (OpenCV: right) is horizontal,
    ``cross(forward, world_z)``, and image y (down) is ``cross(forward, x)``. The look
    direction therefore must not be vertical.

    Attributes
    ----------
    position_mm
        Optical centre [x, y, z] in mm.
    look_at_mm
        A point [x, y, z] in mm on the optical axis.
    focal_length_px
        Focal length in px (same for x and y).
    distortion
        OpenCV coefficients [k1, k2, p1, p2, k3].
    principal_point_px
        [cx, cy] in px (origin at the centre of the top-left pixel); the image centre
        ((width-1)/2, (height-1)/2) when omitted, see :meth:`Camera.sim_principal_point_px`.
    clock_drift_ppm
        Drift of the camera clock against the sync master clock, in parts per million.
    timestamp_jitter_ns
        Standard deviation of the camera's timestamp noise, ns.
    fault_drop_every
        Simulated fault: the camera loses every n-th frame (0: never).
    fault_vanish_after
        Simulated fault: the camera stops answering after n frames, as if unplugged (0: never).
    """

    position_mm: _Vec3
    look_at_mm: _Vec3
    focal_length_px: _Float = Field(gt=0)
    distortion: tuple[_Float, _Float, _Float, _Float, _Float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    principal_point_px: tuple[_Float, _Float] | None = None
    clock_drift_ppm: _Float = Field(default=0.0, ge=-1000, le=1000)
    timestamp_jitter_ns: _Float = Field(default=0.0, ge=0)
    fault_drop_every: _Int = Field(default=0, ge=0)
    fault_vanish_after: _Int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _check_pose(self) -> SimCamera:
        problems = Problems()
        forward = [b - a for a, b in zip(self.position_mm, self.look_at_mm)]
        length = math.sqrt(sum(c * c for c in forward))
        if length == 0:
            problems.add(("look_at_mm",), "expected a point different from position_mm, got "
                         f"{show_value(list(self.look_at_mm))}")
        elif math.hypot(forward[0], forward[1]) < 1e-6 * length:
            problems.add(("look_at_mm",), "expected a look direction that is not exactly vertical "
                         "(the image x axis is defined horizontal), got "
                         f"{show_value(list(self.look_at_mm))} straight above/below position_mm")
        raise_problems(problems)
        return self


class Camera(_Model):
    """One ``[[cameras]]`` entry.

    Attributes
    ----------
    name
        Unique name within the rig (used for session groups and video files).
    backend
        "aravis" (GigE/USB3 Vision via Aravis), "pylon" (Basler pypylon) or "sim".
    id
        Device id or serial number; required for aravis and pylon.
    model
        Camera model, for the record.
    width, height
        Image size in px.
    pixel_format
        GenICam pixel format: "Mono8", "Mono10", "Mono12", "Mono16" (stored as 2 bytes per
        pixel), "BayerRG8" (raw colour mosaic, 1 byte) or "RGB8" (3 bytes).
    exposure_us
        Exposure time in us; must be shorter than the frame period.
    gain_db
        Analogue gain in dB.
    trigger_line
        Hardware trigger input "Line0".."Line3", "Software" triggers, or "FreeRun" (no trigger).
    sim
        Simulated-camera geometry; required for backend "sim", forbidden otherwise.
    """

    name: _Ident
    backend: Literal["aravis", "pylon", "sim"]
    id: _Str | None = None
    model: _Str | None = None
    width: _Int = Field(gt=0, le=_MAX_IMAGE_SIDE_PX)
    height: _Int = Field(gt=0, le=_MAX_IMAGE_SIDE_PX)
    pixel_format: PixelFormat
    exposure_us: _Float = Field(gt=0)
    gain_db: _Float = Field(default=0.0, ge=0)
    trigger_line: TriggerLine
    sim: SimCamera | None = None

    @model_validator(mode="after")
    def _check_backend(self) -> Camera:
        problems = Problems()
        if self.backend == "sim" and self.sim is None:
            problems.add(("sim",), "required key is missing for backend 'sim' (a [cameras.sim] "
                         "table with position_mm, look_at_mm and focal_length_px)")
        if self.backend != "sim" and self.sim is not None:
            problems.add(("sim",), "expected no [cameras.sim] table for backend "
                         f"{self.backend!r} (it is only allowed for backend 'sim'), got a table")
        if self.backend in ("aravis", "pylon") and not (self.id or "").strip():
            problems.add(("id",), f"required key is missing for backend {self.backend!r} "
                         "(the camera's device id or serial number)")
        if self.sim is not None and self.sim.principal_point_px is not None:
            cx, cy = self.sim.principal_point_px
            if not (0 <= cx <= self.width - 1 and 0 <= cy <= self.height - 1):
                problems.add(("sim", "principal_point_px"),
                             f"expected a point inside the {self.width}x{self.height} image "
                             f"(0..{self.width - 1}, 0..{self.height - 1}), got {show_value([cx, cy])}")
        raise_problems(problems)
        return self

    @property
    def bytes_per_pixel(self) -> int:
        """Bytes per stored pixel for this camera's pixel format."""
        return BYTES_PER_PIXEL[self.pixel_format]

    @property
    def frame_bytes(self) -> int:
        """Size of one stored frame in bytes."""
        return self.width * self.height * self.bytes_per_pixel

    def sim_principal_point_px(self) -> tuple[float, float]:
        """The principal point (cx, cy) in px of a sim camera (default: image centre)."""
        if self.sim is None:
            raise ValueError(f"camera {self.name!r} has backend {self.backend!r}, not 'sim'")
        if self.sim.principal_point_px is not None:
            return self.sim.principal_point_px
        return ((self.width - 1) / 2.0, (self.height - 1) / 2.0)


class Sync(_Model):
    """The ``[sync]`` table: the trigger master.

    Attributes
    ----------
    device
        "teensy" (the firmware in ``firmware/``) or "sim" (the simulated twin).
    port
        Serial port: "auto" (found by USB vendor/product id) or a device path such as
        "/dev/ttyACM0" (or "COM3").
    frame_rate_hz
        Trigger rate in Hz, 0 < rate <= 2000.
    pulse_width_us
        Trigger pulse width in us; must be shorter than the frame period.
    board
        Which Teensy: "teensy36", "teensy40" or "teensy41".
    """

    device: Literal["teensy", "sim"]
    port: _Str = "auto"
    frame_rate_hz: _Float = Field(gt=0, le=2000)
    pulse_width_us: _Float = Field(gt=0)
    board: Literal["teensy36", "teensy40", "teensy41"] | None = None

    @property
    def frame_period_us(self) -> float:
        """Time between triggers, us."""
        return 1e6 / self.frame_rate_hz

    @model_validator(mode="after")
    def _check(self) -> Sync:
        problems = Problems()
        if not _PORT.match(self.port):
            problems.add(("port",), "expected 'auto' or a serial device path such as "
                         f"'/dev/ttyACM0', got {self.port!r}")
        if self.pulse_width_us >= self.frame_period_us:
            problems.add(("pulse_width_us",),
                         f"expected less than the frame period {format_number(self.frame_period_us)} us "
                         f"(1e6 / sync.frame_rate_hz = {format_number(self.frame_rate_hz)} Hz), "
                         f"got {format_number(self.pulse_width_us)}")
        raise_problems(problems)
        return self


class Imu(_Model):
    """One ``[[imus]]`` entry: an MPU-9250 read by the Teensy, FSYNC tied to the trigger.

    Attributes
    ----------
    name
        Unique name within the rig.
    placement
        Where it is worn, e.g. "tibia_L".
    gyro_range_dps
        Full scale in degrees per second: 250, 500, 1000 or 2000.
    accel_range_g
        Full scale in g: 2, 4, 8 or 16.
    rate_hz
        Sample rate in Hz (MPU-9250 maximum 8000); at least twice the frame rate.
    spi_cs_pin
        Teensy pin of the SPI chip select.
    """

    name: _Ident
    placement: _Name
    gyro_range_dps: Literal[250, 500, 1000, 2000]
    accel_range_g: Literal[2, 4, 8, 16]
    rate_hz: _Float = Field(gt=0, le=8000)
    spi_cs_pin: _Int | None = Field(default=None, ge=0, le=255)


class Storage(_Model):
    """The ``[storage]`` table: where and how a recording is written.

    Attributes
    ----------
    directory
        Output folder; a relative path is relative to the working directory of the command.
    video
        How frames are stored while recording: "raw" (uncompressed pixels in the session,
        HDF5 SWMR), "lzf" (the same with HDF5's lossless LZF filter: much smaller for mostly
        uniform images), "blosc" (lossless Blosc-LZ4 from the hdf5plugin package: about 4x
        less CPU than LZF and smaller; readers need ``import hdf5plugin``, see
        :mod:`lab.hdf5_filters`), "hdf5" (an alias of "raw"); "magicyuv" is reserved for a
        live lossless video file (convert afterwards with ``lab transcode`` meanwhile).
    queue_frames
        Bounded queue per camera writer, in frames (>= 4).
    min_free_gb
        Refuse to record with less free disk space than this, GB.
    flush_interval_s
        Longest time between flushes of the session file, s (0 < t <= 1).
    """

    directory: _Str = "."
    video: Literal["raw", "lzf", "blosc", "hdf5", "magicyuv"] = "raw"
    queue_frames: _Int = Field(default=256, ge=4)
    min_free_gb: _Float = Field(default=10.0, ge=0)
    flush_interval_s: _Float = Field(default=1.0, gt=0, le=1)


class CalibrationBoard(_Model):
    """The ``[calibration_board]`` table: a ChArUco board.

    Attributes
    ----------
    type
        Only "charuco".
    squares_x, squares_y
        Number of chessboard squares along x and y (>= 2).
    square_mm
        Side of a chessboard square, mm.
    marker_mm
        Side of an ArUco marker, mm (smaller than the square).
    dictionary
        OpenCV predefined dictionary name, e.g. "DICT_4X4_50" (see :data:`ARUCO_DICTIONARIES`).
    legacy_pattern
        True for boards generated by OpenCV < 4.6 with an even number of rows.
    """

    type: Literal["charuco"]
    squares_x: _Int = Field(ge=2, le=1000)
    squares_y: _Int = Field(ge=2, le=1000)
    square_mm: _Float = Field(gt=0)
    marker_mm: _Float = Field(gt=0)
    dictionary: _Str
    legacy_pattern: _Bool = False

    @property
    def n_markers(self) -> int:
        """Number of ArUco markers on the board (one in every other square)."""
        return (self.squares_x * self.squares_y) // 2

    @model_validator(mode="after")
    def _check(self) -> CalibrationBoard:
        problems = Problems()
        if self.marker_mm >= self.square_mm:
            problems.add(("marker_mm",), "expected less than calibration_board.square_mm = "
                         f"{format_number(self.square_mm)} mm (the marker sits inside a square), "
                         f"got {format_number(self.marker_mm)}")
        if self.dictionary not in ARUCO_DICTIONARIES:
            names = list(ARUCO_DICTIONARIES)
            problems.add(("dictionary",), "expected one of " + ", ".join(map(repr, names))
                         + f", got {self.dictionary!r}" + suggest(self.dictionary, names))
        elif ARUCO_DICTIONARIES[self.dictionary] < self.n_markers:
            problems.add(("dictionary",), f"expected a dictionary with at least {self.n_markers} "
                         f"markers for a {self.squares_x}x{self.squares_y} board, got "
                         f"{self.dictionary!r} ({ARUCO_DICTIONARIES[self.dictionary]} markers)")
        raise_problems(problems)
        return self


class Animal(_Model):
    """The ``[animal]`` table.

    Attributes
    ----------
    species
        "rat" or "mouse".
    weight_g
        Body weight in g, within :data:`SPECIES_WEIGHT_RANGE_G` for the species.
    skeleton
        A built-in skeleton name (e.g. "acm-rodent", no suffix) or a path ending in ".toml",
        relative to the rig file's folder; see :meth:`Rig.skeleton_path`.
    """

    species: Literal["rat", "mouse"]
    weight_g: _Float = Field(gt=0)
    skeleton: _Name

    @model_validator(mode="after")
    def _check(self) -> Animal:
        problems = Problems()
        low, high = SPECIES_WEIGHT_RANGE_G[self.species]
        if not low <= self.weight_g <= high:
            problems.add(("weight_g",), f"expected a plausible {self.species} weight between "
                         f"{format_number(low)} and {format_number(high)} g, got {format_number(self.weight_g)}")
        if not self.skeleton.endswith(".toml") and not _BUILTIN_NAME.match(self.skeleton):
            problems.add(("skeleton",), "expected a built-in skeleton name (letters, digits, '-', "
                         f"'_') or a path ending in '.toml', got {self.skeleton!r}")
        raise_problems(problems)
        return self


class Arena(_Model):
    """The ``[arena]`` table: the box the animal moves in, all in mm.

    The arena frame has its origin at the floor centre, x along ``length_mm``, y along
    ``width_mm``, z up; ``wall_height_mm`` is the height of the walls.
    """

    length_mm: _Float = Field(gt=0)
    width_mm: _Float = Field(gt=0)
    wall_height_mm: _Float = Field(default=0.0, ge=0)


class Rig(_Model):
    """A whole rig file (frozen), one attribute per section; see :func:`load_rig`."""

    rig: RigInfo
    cameras: tuple[Camera, ...] = Field(min_length=1)
    sync: Sync
    imus: tuple[Imu, ...] = ()
    storage: Storage = Storage()
    calibration_board: CalibrationBoard
    animal: Animal
    arena: Arena | None = None

    _source: str = PrivateAttr(default="<string>")
    _base_dir: Path | None = PrivateAttr(default=None)
    _text: str | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _check(self) -> Rig:
        problems = Problems()
        _check_unique(problems, "cameras", [c.name for c in self.cameras])
        _check_unique(problems, "imus", [i.name for i in self.imus])
        period = self.sync.frame_period_us
        for i, cam in enumerate(self.cameras):
            if cam.exposure_us >= period:
                problems.add(("cameras", i, "exposure_us"),
                             f"expected less than the frame period {format_number(period)} us "
                             f"(1e6 / sync.frame_rate_hz = {format_number(self.sync.frame_rate_hz)} Hz), "
                             f"got {format_number(cam.exposure_us)}")
        for i, imu in enumerate(self.imus):
            if imu.rate_hz < 2 * self.sync.frame_rate_hz:
                problems.add(("imus", i, "rate_hz"),
                             f"expected at least {format_number(2 * self.sync.frame_rate_hz)} Hz, twice "
                             f"sync.frame_rate_hz = {format_number(self.sync.frame_rate_hz)} Hz, so that "
                             f"consecutive FSYNC frame marks fall on different samples and do "
                             f"not merge, got {format_number(imu.rate_hz)}")
        raise_problems(problems)
        return self

    # --- provenance -------------------------------------------------------------------
    @property
    def source(self) -> str:
        """Where the rig was read from: the file path as given, or the ``source`` label."""
        return self._source

    @property
    def toml_text(self) -> str | None:
        """The verbatim TOML text this rig was parsed from (stored in sessions)."""
        return self._text

    @property
    def base_dir(self) -> Path | None:
        """Folder that relative paths in the file are resolved against (the rig file's folder)."""
        return self._base_dir

    # --- derived quantities -----------------------------------------------------------
    @property
    def name(self) -> str:
        """The rig's name (``[rig] name``)."""
        return self.rig.name

    @property
    def frame_period_us(self) -> float:
        """Time between camera triggers, us (1e6 / sync.frame_rate_hz)."""
        return self.sync.frame_period_us

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Camera names in file order."""
        return tuple(c.name for c in self.cameras)

    def data_rate_bytes_per_s(self) -> float:
        """Raw video data rate of all cameras together, bytes/s.

        Returns
        -------
        float
            Sum over cameras of width * height * bytes per pixel * sync.frame_rate_hz.
        """
        return float(sum(c.frame_bytes for c in self.cameras) * self.sync.frame_rate_hz)

    def camera(self, name: str) -> Camera:
        """The camera called ``name``; RigFileError listing the cameras if there is none."""
        return self._lookup("cameras", self.cameras, name)

    def imu(self, name: str) -> Imu:
        """The IMU called ``name``; RigFileError listing the IMUs if there is none."""
        return self._lookup("imus", self.imus, name)

    def _lookup(self, section: str, items: tuple[Any, ...], name: str) -> Any:
        names = [item.name for item in items]
        if name in names:
            return items[names.index(name)]
        raise RigFileError(f"{self._source}: {section}: expected one of "
                           + (", ".join(map(repr, names)) or "(none defined)")
                           + f", got {name!r}" + suggest(name, names))

    def skeleton_path(self) -> tuple[Literal["builtin"], str] | Path:
        """Resolve ``animal.skeleton``.

        Returns
        -------
        tuple or Path
            ``("builtin", name)`` for ``recon/skeletons/<name>.toml``, else the absolute path of
            the file (a relative path is relative to the rig file's folder).

        Raises
        ------
        RigFileError
            If the built-in or the file does not exist (the message lists the built-ins), or a
            relative path cannot be resolved because the rig was parsed without ``base_dir``.
        """
        ref = self.animal.skeleton
        if not ref.endswith(".toml"):
            available = builtin_skeleton_names()
            if ref not in available:
                raise RigFileError(
                    f"{self._source}: animal.skeleton: expected a built-in skeleton name (one of "
                    + (", ".join(map(repr, available)) or "none installed")
                    + f") or a path ending in '.toml', got {ref!r}" + suggest(ref, available))
            return ("builtin", ref)
        path = Path(ref).expanduser()
        if not path.is_absolute():
            if self._base_dir is None:
                raise RigFileError(f"{self._source}: animal.skeleton: cannot resolve the relative "
                                   f"path {ref!r}: the rig was parsed from text without base_dir")
            path = self._base_dir / path
        path = path.resolve()
        if not path.is_file():
            raise RigFileError(f"{self._source}: animal.skeleton: expected an existing skeleton "
                               f"file (relative paths are relative to the rig file's folder), "
                               f"got {ref!r} "
                               f"-> {path} which does not exist")
        return path


def builtin_skeleton_names() -> list[str]:
    """Names of the skeleton definitions shipped in the package ``recon.skeletons``, sorted."""
    try:
        folder = importlib.resources.files(_SKELETON_PACKAGE)
    except ModuleNotFoundError:
        log.debug("package %s not importable: no built-in skeletons", _SKELETON_PACKAGE)
        return []
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir()
                  if p.is_file() and p.name.endswith(".toml"))


# --- loading ----------------------------------------------------------------------------


def load_rig(path: str | Path) -> Rig:
    """Read and validate a rig file.

    Parameters
    ----------
    path
        The TOML file; error messages name it as given, relative paths in it resolve
        against its folder.

    Raises
    ------
    RigFileError
        If the file cannot be read, is not TOML, or does not match the schema; the message
        lists every problem, one per line.
    """
    path = Path(path)
    source = str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise RigFileError(f"{source}: rig file not found (expected an existing .toml file)"
                           ) from None
    except IsADirectoryError:
        raise RigFileError(f"{source}: expected a rig file (.toml), got a directory") from None
    except OSError as exc:
        raise RigFileError(f"{source}: cannot read the rig file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RigFileError(f"{source}: expected UTF-8 text, got an undecodable byte at offset "
                           f"{exc.start}") from None
    rig = parse_rig(text, source=source, base_dir=path.resolve().parent)
    log.debug("loaded rig %r from %s", rig.name, source)
    return rig


def parse_rig(text: str, source: str = "<string>", base_dir: str | Path | None = None) -> Rig:
    """Validate rig TOML text.

    Parameters
    ----------
    text
        The TOML document, kept verbatim in :attr:`Rig.toml_text`.
    source
        Name used in error messages (the file path, or e.g. "session.h5:/rig").
    base_dir
        Folder for relative paths in the rig (the skeleton file); None if unknown.

    Raises
    ------
    RigFileError
        If the text is not TOML or does not match the schema (every problem, one per line).
    """
    rig = parse_toml_model(text, source, Rig, RigFileError)
    rig._source = source
    rig._text = text
    rig._base_dir = Path(base_dir).resolve() if base_dir is not None else None
    return rig


def _check_unique(problems: Problems, section: str, names: list[str]) -> None:
    first: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in first:
            problems.add((section, i, "name"), f"expected a name unique among {section}, got "
                         f"{name!r} (already used by {section}[{first[name]}])")
        else:
            first[name] = i
