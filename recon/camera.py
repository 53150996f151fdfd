"""Pinhole cameras with OpenCV's five-coefficient distortion: the camera model.

One :class:`Camera` per view and a :class:`CameraSet` of them, each built through one
validated constructor; projection and undistortion are in :mod:`recon.projection`.

Frames and units
----------------
* World (arena) frame: mm, z up.
* Camera frame (OpenCV): x to the image right, y to the image bottom, z forward along the
  optical axis. A world point ``X`` (mm) is ``X_c = R X + t`` in the camera frame.
* Image coordinates: px, origin at the centre of the top-left pixel (OpenCV).
* Distortion: OpenCV's ``k1, k2, p1, p2, k3`` on normalised coordinates (the model is
  written out in :mod:`recon.projection`).

Array shapes in docstrings use the axis names of :mod:`lab.axes` (``camera``, ``xy``,
``xyz``); ``...`` stands for any leading (batch) axes.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch

from lab.errors import InputDataError
from recon.rotations import rotation_matrix_from_rvec, rvec_from_rotation_matrix

#: Names of the distortion coefficients, in OpenCV's order (axis ``coefficient``).
DISTORTION_COEFFICIENT_NAMES: tuple[str, ...] = ("k1", "k2", "p1", "p2", "k3")
#: Largest accepted ``max|R^T R - I|`` and ``|det R - 1|`` of a rotation matrix.
ROTATION_TOLERANCE = 1e-6

ArrayLike = npt.ArrayLike


# --------------------------------------------------------------------------- validation


def _numeric_array(value: object, camera_name: str, field_name: str,
                   shape: tuple[int, ...]) -> np.ndarray:
    """Return ``value`` as a read-only finite float64 array of ``shape`` or raise InputDataError."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputDataError(
            f"camera {camera_name!r}: field {field_name!r} must be numeric with shape {shape}; "
            f"got {value!r}") from error
    if array.shape != shape:
        raise InputDataError(
            f"camera {camera_name!r}: field {field_name!r} must have shape {shape}; "
            f"got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputDataError(
            f"camera {camera_name!r}: field {field_name!r} must be finite; got {array.tolist()}")
    array.setflags(write=False)
    return array


def _positive_scalar(value: object, camera_name: str, field_name: str) -> float:
    scalar = float(_numeric_array(value, camera_name, field_name, ()))
    if scalar <= 0:
        raise InputDataError(
            f"camera {camera_name!r}: field {field_name!r} must be a positive number of px; "
            f"got {scalar}")
    return scalar


def _image_size(value: object, camera_name: str) -> tuple[int, int]:
    size = _numeric_array(value, camera_name, "image_size", (2,))
    if np.any(size <= 0) or np.any(size != np.round(size)):
        raise InputDataError(
            f"camera {camera_name!r}: field 'image_size' must be two positive integers "
            f"(width, height) in px; got {size.tolist()}")
    return int(size[0]), int(size[1])


def _check_rotation(rotation: np.ndarray, camera_name: str) -> None:
    orthonormality_error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    determinant = float(np.linalg.det(rotation))
    if orthonormality_error > ROTATION_TOLERANCE or abs(determinant - 1.0) > ROTATION_TOLERANCE:
        raise InputDataError(
            f"camera {camera_name!r}: field 'rotation' must be a proper rotation matrix "
            f"(orthonormal with determinant +1, within {ROTATION_TOLERANCE}); got "
            f"max|R^T R - I| = {orthonormality_error:.3g} and det R = {determinant:.6g}")


# --------------------------------------------------------------------------- cameras


class OpenCVCamera(NamedTuple):
    """A camera in OpenCV's terms, ready for ``cv2.projectPoints`` and friends."""

    camera_matrix: np.ndarray  #: K, shape (3, 3), px
    dist_coeffs: np.ndarray  #: (k1, k2, p1, p2, k3), shape (5,)
    rvec: np.ndarray  #: world-to-camera rotation vector, shape (3,), rad
    tvec: np.ndarray  #: world-to-camera translation, shape (3,), mm
    image_size: tuple[int, int]  #: (width, height), px


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera: intrinsics, OpenCV distortion and world-to-camera pose.

    Build it with :meth:`create`, :meth:`from_opencv` or :func:`look_at`. Every
    construction (``dataclasses.replace`` included) is validated in ``__post_init__``,
    which raises :class:`lab.errors.InputDataError` naming the camera and the field.
    Equality is identity (the fields hold arrays).

    Attributes
    ----------
    name
        Unique name of the camera in its rig.
    fx, fy
        Focal lengths, px, positive.
    cx, cy
        Principal point, px (origin at the centre of the top-left pixel).
    distortion
        ``(k1, k2, p1, p2, k3)``, shape ``(coefficient,)`` = (5,), read-only.
    rotation
        World-to-camera rotation R, shape (3, 3), proper rotation, read-only.
    translation_mm
        World-to-camera translation t, shape ``(xyz,)``, mm: ``X_c = R X + t``.
    image_size
        ``(width, height)``, px.
    """

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: np.ndarray
    rotation: np.ndarray
    translation_mm: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise InputDataError(
                f"camera field 'name' must be a non-empty string; got {self.name!r}")
        name = self.name
        values = {
            "fx": _positive_scalar(self.fx, name, "fx"),
            "fy": _positive_scalar(self.fy, name, "fy"),
            "cx": float(_numeric_array(self.cx, name, "cx", ())),
            "cy": float(_numeric_array(self.cy, name, "cy", ())),
            "distortion": _numeric_array(self.distortion, name, "distortion", (5,)),
            "rotation": _numeric_array(self.rotation, name, "rotation", (3, 3)),
            "translation_mm": _numeric_array(self.translation_mm, name, "translation_mm", (3,)),
            "image_size": _image_size(self.image_size, name),
        }
        _check_rotation(values["rotation"], name)  # type: ignore[arg-type]
        for field_name, value in values.items():
            object.__setattr__(self, field_name, value)

    @classmethod
    def create(cls, name: str, *, fx: float, fy: float, cx: float, cy: float,
               image_size: tuple[int, int], translation_mm: ArrayLike,
               rotation: ArrayLike | None = None, rvec: ArrayLike | None = None,
               distortion: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0)) -> Camera:
        """Build a validated camera; give the rotation either as ``rotation`` or ``rvec``.

        Parameters
        ----------
        name, fx, fy, cx, cy, image_size, distortion
            As the attributes of :class:`Camera`.
        translation_mm
            t of ``X_c = R X + t``, shape ``(xyz,)``, mm.
        rotation, rvec
            World-to-camera R as a (3, 3) matrix, or as OpenCV's rotation vector (3,), rad.

        Raises
        ------
        InputDataError
            If a field has the wrong shape, is not finite, a focal length is not positive,
            R is not a proper rotation, or not exactly one of ``rotation``/``rvec`` is given.
        """
        if (rotation is None) == (rvec is None):
            raise InputDataError(
                f"camera {name!r}: give exactly one of the fields 'rotation' (3, 3) and "
                f"'rvec' (3,)")
        if rvec is not None:
            rotation = rotation_matrix_from_rvec(_numeric_array(rvec, name, "rvec", (3,)))
        return cls(name=name, fx=fx, fy=fy, cx=cx, cy=cy,
                   distortion=distortion,  # type: ignore[arg-type]
                   rotation=rotation,  # type: ignore[arg-type]
                   translation_mm=translation_mm,  # type: ignore[arg-type]
                   image_size=image_size)

    @classmethod
    def from_opencv(cls, name: str, camera_matrix: ArrayLike, dist_coeffs: ArrayLike,
                    rvec: ArrayLike, tvec: ArrayLike, image_size: tuple[int, int]) -> Camera:
        """Build a camera from OpenCV's calibration outputs.

        Parameters
        ----------
        name, image_size
            As the attributes of :class:`Camera`.
        camera_matrix
            K, shape (3, 3), px, without skew.
        dist_coeffs
            4, 5 or more OpenCV coefficients, shaped (n,), (1, n) or (n, 1); those after
            ``k3`` must be zero (no rational, thin-prism or tilt terms in this model).
        rvec, tvec
            World-to-camera rotation vector (rad) and translation (mm), 3 values each.

        Raises
        ------
        InputDataError
            If K has skew or a wrong last row, or the coefficients need a richer model.
        """
        k = _numeric_array(camera_matrix, name, "camera_matrix", (3, 3))
        if abs(k[0, 1]) > 1e-9 * abs(k[0, 0]) or np.any(k[1:, 0] != 0) or k[2, 1] != 0 \
                or k[2, 2] != 1:
            raise InputDataError(
                f"camera {name!r}: field 'camera_matrix' must be [[fx, 0, cx], [0, fy, cy], "
                f"[0, 0, 1]] (no skew); got {k.tolist()}")
        coefficients = np.ravel(_numeric_array(dist_coeffs, name, "dist_coeffs",
                                               np.shape(dist_coeffs)))
        if coefficients.size < 4 or np.any(coefficients[5:] != 0):
            raise InputDataError(
                f"camera {name!r}: field 'dist_coeffs' must hold (k1, k2, p1, p2[, k3]) with any "
                f"further OpenCV coefficients zero; got {coefficients.tolist()}")
        distortion = np.zeros(5)
        distortion[:min(5, coefficients.size)] = coefficients[:5]
        return cls.create(name, fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2],
                          image_size=image_size, distortion=distortion,
                          rvec=np.ravel(_numeric_array(rvec, name, "rvec", np.shape(rvec))),
                          translation_mm=np.ravel(_numeric_array(tvec, name, "tvec",
                                                                 np.shape(tvec))))

    def to_opencv(self) -> OpenCVCamera:
        """K, dist_coeffs, rvec and tvec as OpenCV takes them (new writable arrays)."""
        return OpenCVCamera(self.camera_matrix, np.array(self.distortion), self.rvec,
                            np.array(self.translation_mm), self.image_size)

    @property
    def camera_matrix(self) -> np.ndarray:
        """K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], shape (3, 3), px."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    K = camera_matrix

    @property
    def focal_px(self) -> np.ndarray:
        """``(fx, fy)``, shape ``(xy,)``, px."""
        return np.array([self.fx, self.fy])

    @property
    def principal_point_px(self) -> np.ndarray:
        """``(cx, cy)``, shape ``(xy,)``, px."""
        return np.array([self.cx, self.cy])

    @property
    def rvec(self) -> np.ndarray:
        """R as a rotation vector (OpenCV's ``rvec``), shape ``(xyz,)``, rad."""
        return rvec_from_rotation_matrix(self.rotation)

    @property
    def centre_mm(self) -> np.ndarray:
        """Optical centre in the world frame, ``-R^T t``, shape ``(xyz,)``, mm."""
        return -self.rotation.T @ self.translation_mm

    @property
    def optical_axis(self) -> np.ndarray:
        """Viewing direction (camera +z) in the world frame, unit vector, shape ``(xyz,)``."""
        return np.array(self.rotation[2])

    def is_inside_image(self, uv_px: ArrayLike) -> np.ndarray:
        """Whether image points lie on the sensor, shape ``(...)`` bool (NaN is outside).

        Parameters
        ----------
        uv_px
            Shape ``(..., xy)``, px; the sensor spans ``[-0.5, width - 0.5]`` by
            ``[-0.5, height - 0.5]`` (pixel centres at integers).
        """
        uv = np.asarray(uv_px, dtype=np.float64)
        width, height = self.image_size
        with np.errstate(invalid="ignore"):
            return ((uv[..., 0] >= -0.5) & (uv[..., 0] <= width - 0.5)
                    & (uv[..., 1] >= -0.5) & (uv[..., 1] <= height - 0.5))


def look_at(name: str, position_mm: ArrayLike, target_mm: ArrayLike, *,
            focal_px: float | tuple[float, float], image_size: tuple[int, int],
            up: ArrayLike = (0.0, 0.0, 1.0), principal_point_px: ArrayLike | None = None,
            distortion: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0)) -> Camera:
    """A camera at ``position_mm`` whose optical axis passes through ``target_mm``.

    The camera's z axis points at the target, its x axis (image right) is ``z x up``
    normalised, and its y axis (image down) is ``z x x``; so ``up`` appears towards the
    top of the image. For simulated rigs and tests.

    Parameters
    ----------
    name, image_size, distortion
        As the attributes of :class:`Camera`.
    position_mm, target_mm
        Optical centre and a point on the optical axis, world frame, shape ``(xyz,)``, mm.
    focal_px
        One focal length for both axes, or ``(fx, fy)``, px.
    up
        World direction that should appear upwards in the image, shape ``(xyz,)``; must not
        be parallel to the viewing direction.
    principal_point_px
        ``(cx, cy)``, px; by default the image centre ``((width - 1) / 2, (height - 1) / 2)``.

    Raises
    ------
    InputDataError
        If the target equals the position, ``up`` is parallel to the viewing direction, or a
        camera field is invalid.
    """
    position = _numeric_array(position_mm, name, "position_mm", (3,))
    target = _numeric_array(target_mm, name, "target_mm", (3,))
    up_vector = _numeric_array(up, name, "up", (3,))
    forward = target - position
    if np.linalg.norm(forward) == 0:
        raise InputDataError(f"camera {name!r}: field 'target_mm' equals 'position_mm'")
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up_vector)
    if np.linalg.norm(right) < 1e-9 * max(np.linalg.norm(up_vector), 1e-300):
        raise InputDataError(
            f"camera {name!r}: field 'up' {up_vector.tolist()} is parallel to the viewing "
            f"direction {forward.tolist()}")
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    focal = _numeric_array(focal_px if np.ndim(focal_px) else (focal_px, focal_px), name,
                           "focal_px", (2,))
    width, height = _image_size(image_size, name)
    centre = ((width - 1) / 2, (height - 1) / 2) if principal_point_px is None \
        else _numeric_array(principal_point_px, name, "principal_point_px", (2,))
    return Camera.create(name, fx=focal[0], fy=focal[1], cx=centre[0], cy=centre[1],
                         image_size=(width, height), rotation=rotation,
                         translation_mm=-rotation @ position, distortion=distortion)


_STACKED_FIELDS = ("focal_px", "principal_point_px", "distortion", "rotation", "translation_mm")


@dataclass(frozen=True)
class CameraTensors:
    """Stacked camera parameters as torch tensors, for :func:`recon.projection.project_torch`
    and optimisers.

    Any field may require grad (for calibration refinement); build the rotation from
    rotation vectors with :func:`recon.rotations.rotation_matrix_from_rvec_torch` to optimise it. Shapes:
    ``focal_px`` and ``principal_point_px`` ``(camera, xy)`` px, ``distortion``
    ``(camera, coefficient)`` = (C, 5), ``rotation`` (world to camera) ``(camera, 3, 3)``,
    ``translation_mm`` ``(camera, xyz)`` mm.
    """

    focal_px: torch.Tensor
    principal_point_px: torch.Tensor
    distortion: torch.Tensor
    rotation: torch.Tensor
    translation_mm: torch.Tensor

    @property
    def requires_grad(self) -> bool:
        """Whether any of the parameters requires grad."""
        return any(getattr(self, name).requires_grad for name in _STACKED_FIELDS)

    def __post_init__(self) -> None:
        count = self.focal_px.shape[0] if self.focal_px.ndim == 2 else -1
        for field_name, trailing in zip(_STACKED_FIELDS, ((2,), (2,), (5,), (3, 3), (3,)),
                                        strict=True):
            shape = tuple(getattr(self, field_name).shape)
            if shape != (count, *trailing):
                raise ValueError(f"CameraTensors.{field_name} must have shape "
                                 f"{(count, *trailing)}; got {shape}")

    def to(self, dtype: torch.dtype, device: torch.device | str | None = None) -> CameraTensors:
        """The same parameters cast to ``dtype`` on ``device`` (differentiably)."""
        return CameraTensors(*(getattr(self, name).to(dtype=dtype, device=device)
                               for name in _STACKED_FIELDS))


@dataclass(frozen=True, eq=False)
class CameraSet:
    """An ordered rig of cameras with unique names; the camera axis of every array follows it.

    Build it with :meth:`create`. Indexing takes a position or a name.

    Attributes
    ----------
    cameras
        The cameras, in camera-axis order.
    names
        Their names.
    focal_px, principal_point_px
        Shape ``(camera, xy)``, px.
    distortion
        Shape ``(camera, coefficient)`` = (C, 5).
    rotation
        World-to-camera R, shape ``(camera, 3, 3)``.
    translation_mm
        World-to-camera t, shape ``(camera, xyz)``, mm.
    centres_mm
        Optical centres in the world frame, shape ``(camera, xyz)``, mm.

    The arrays are read-only.
    """

    cameras: tuple[Camera, ...]
    names: tuple[str, ...] = field(init=False)
    focal_px: np.ndarray = field(init=False, repr=False)
    principal_point_px: np.ndarray = field(init=False, repr=False)
    distortion: np.ndarray = field(init=False, repr=False)
    rotation: np.ndarray = field(init=False, repr=False)
    translation_mm: np.ndarray = field(init=False, repr=False)
    centres_mm: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cameras = tuple(self.cameras)
        if not cameras:
            raise InputDataError("camera set field 'cameras' must hold at least one camera")
        for camera in cameras:
            if not isinstance(camera, Camera):
                raise InputDataError(
                    f"camera set field 'cameras' must hold Camera objects; got {type(camera)}")
        names = tuple(camera.name for camera in cameras)
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise InputDataError(
                f"camera set: field 'name' must be unique among cameras; repeated: {duplicates}")
        object.__setattr__(self, "cameras", cameras)
        object.__setattr__(self, "names", names)
        for field_name in (*_STACKED_FIELDS, "centre_mm"):
            stacked = np.stack([getattr(camera, field_name) for camera in cameras])
            stacked.setflags(write=False)
            object.__setattr__(self, "centres_mm" if field_name == "centre_mm" else field_name,
                               stacked)

    @classmethod
    def create(cls, cameras: Iterable[Camera]) -> CameraSet:
        """Build a validated camera set, keeping the given order.

        Raises InputDataError if there are no cameras, an item is not a Camera or names repeat.
        """
        return cls(tuple(cameras))

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    def __getitem__(self, key: int | str) -> Camera:
        return self.cameras[self.index(key)] if isinstance(key, str) else self.cameras[key]

    def index(self, name: str) -> int:
        """Position of the camera called ``name`` on the camera axis (InputDataError if none)."""
        if name not in self.names:
            raise InputDataError(f"no camera named {name!r}; cameras: {list(self.names)}")
        return self.names.index(name)

    def to_torch(self, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> CameraTensors:
        """The stacked parameters as new tensors (not requiring grad)."""
        return CameraTensors(*(torch.tensor(np.array(getattr(self, name)), dtype=dtype,
                                            device=device) for name in _STACKED_FIELDS))


CameraLike = Camera | CameraSet
