"""Named array axes and units: the one vocabulary for the ``dims`` and ``units`` attributes.

Every dataset in a session carries ``dims`` (one name per axis, from the constants
below) and ``units`` (from :data:`UNITS`). Algorithms document their array shapes
with the same names, e.g. ``(frame, camera, marker, xy)``.
"""

from __future__ import annotations

FRAME = "frame"
CAMERA = "camera"
MARKER = "marker"
JOINT = "joint"
BONE = "bone"
LENGTH_GROUP = "length_group"
STATE = "state"
STATE2 = "state2"  # second state axis of a covariance matrix
ITERATION = "iteration"
SAMPLE = "sample"
TRIGGER = "trigger"
CLOCK_PAIR = "clock_pair"  # (teensy_ns, host_ns)
RECORD = "record"
XY = "xy"
XYZ = "xyz"
ROW = "row"
COL = "col"
COEFFICIENT = "coefficient"
PAW = "paw"
STATISTIC = "statistic"  # (count, mean, median, rmse, p95)
BOUND = "bound"  # (low, high)
SEGMENT = "segment"  # a block of frames processed together (e.g. one EM fit of a reconstruction)
VIEW = "view"  # one synchronised frame of a calibration recording (a board pose)
OBSERVATION = "observation"  # one row of a flat table of detections (e.g. board corners)
BYTE = "byte"  # one byte of a raw device record (e.g. the 14 MPU-9250 data registers)
MEMBER = "member"  # one member of an ensemble (e.g. a skeleton learned on a bootstrap resample)

#: Every axis name a session may use.
AXES: frozenset[str] = frozenset(
    {
        FRAME, CAMERA, MARKER, JOINT, BONE, LENGTH_GROUP, STATE, STATE2, ITERATION,
        SAMPLE, TRIGGER, CLOCK_PAIR, RECORD, XY, XYZ, ROW, COL, COEFFICIENT, PAW, STATISTIC, BOUND, SEGMENT,
        VIEW, OBSERVATION, BYTE, MEMBER,
    }
)

#: Units used in sessions (see the units table in the design overview).
UNITS: dict[str, str] = {
    "mm": "millimetre; 3D positions are in the arena frame (z up)",
    "px": "pixel; image origin at the centre of the top-left pixel (OpenCV)",
    "ns": "nanosecond, int64, on the Teensy master clock unless stated",
    "rad": "radian",
    "rad/s": "radian per second",
    "m/s^2": "metre per second squared",
    "g": "gram",
    "1": "dimensionless (counts, indices, flags, normalised quantities)",
    "us": "microsecond",
    "s": "second (durations such as wall times)",
    "Hz": "hertz",
    "degC": "degree Celsius",
}


def check_dims(dims: tuple[str, ...] | list[str], ndim: int) -> tuple[str, ...]:
    """Validate a ``dims`` tuple against an array's number of axes.

    Parameters
    ----------
    dims
        One axis name per array axis, each in :data:`AXES`.
    ndim
        The array's number of axes.

    Returns
    -------
    tuple of str
        ``dims`` as a tuple.

    Raises
    ------
    ValueError
        If the count differs or a name is not a known axis (a programming error).
    """
    dims = tuple(dims)
    if len(dims) != ndim:
        raise ValueError(f"dims {dims} name {len(dims)} axes but the array has {ndim}")
    unknown = [d for d in dims if d not in AXES]
    if unknown:
        raise ValueError(f"unknown axis names {unknown}; known: {sorted(AXES)}")
    return dims


def check_units(units: str) -> str:
    """Validate a units string against :data:`UNITS` (a programming error if unknown)."""
    if units not in UNITS:
        raise ValueError(f"unknown units {units!r}; known: {sorted(UNITS)}")
    return units
