"""Pinhole cameras with OpenCV's five-coefficient distortion: model, projection, undistortion.

Frames and units
----------------
* World (arena) frame: mm, z up.
* Camera frame (OpenCV): x to the image right, y to the image bottom, z forward along the
  optical axis. A world point ``X`` (mm) is ``X_c = R X + t`` in the camera frame.
* Image coordinates: px, origin at the centre of the top-left pixel (OpenCV).

Model (exactly OpenCV's ``k1, k2, p1, p2, k3``), on normalised coordinates::

    x = X_c / Z_c,  y = Y_c / Z_c,  r2 = x**2 + y**2
    radial = 1 + k1 r2 + k2 r2**2 + k3 r2**3
    x_d = x radial + 2 p1 x y + p2 (r2 + 2 x**2)
    y_d = y radial + p1 (r2 + 2 y**2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

The distortion polynomial and the projection are written once, in torch
(:func:`distort_normalised_torch`, :func:`project_torch`); the numpy functions wrap them.
Array shapes in docstrings use the axis names of :mod:`lab.axes` (``camera``, ``xy``,
``xyz``); ``...`` stands for any leading (batch) axes.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch

from lab.errors import InputDataError
from recon.rotations import rotation_matrix_from_rvec, rvec_from_rotation_matrix
from recon.tensor_layout import transpose_into

logger = logging.getLogger(__name__)

#: Names of the distortion coefficients, in OpenCV's order (axis ``coefficient``).
DISTORTION_COEFFICIENT_NAMES: tuple[str, ...] = ("k1", "k2", "p1", "p2", "k3")
#: Largest accepted ``max|R^T R - I|`` and ``|det R - 1|`` of a rotation matrix.
ROTATION_TOLERANCE = 1e-6
#: Default Newton stopping threshold of :func:`undistort_points` (normalised units; about
#: 1e-9 px at a focal length of 1000 px). Newton converges quadratically, so the remaining
#: error after the last step is far below this.
UNDISTORT_TOLERANCE = 1e-12
#: Default iteration cap of :func:`undistort_points`; realistic lenses need fewer than 10.
UNDISTORT_MAX_ITERATIONS = 50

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
    """Stacked camera parameters as torch tensors, for :func:`project_torch` and optimisers.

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


# --------------------------------------------------------------------------- projection


class TorchProjection(NamedTuple):
    """Result of :func:`project_torch`."""

    uv_px: torch.Tensor  #: image points, (..., camera, xy) px; NaN where depth <= 0
    depth_mm: torch.Tensor  #: camera-frame Z_c, (..., camera) mm; <= 0 means behind the camera


def distort_normalised_torch(xy: torch.Tensor, distortion: torch.Tensor) -> torch.Tensor:
    """Apply OpenCV's five-coefficient distortion to normalised image coordinates.

    Parameters
    ----------
    xy
        Ideal normalised coordinates ``(X_c/Z_c, Y_c/Z_c)``, shape ``(..., xy)``.
    distortion
        ``(k1, k2, p1, p2, k3)``, shape ``(..., coefficient)`` broadcastable against ``xy``'s
        leading axes (e.g. ``(camera, 5)`` for ``xy`` of shape ``(..., camera, 2)``).

    Returns
    -------
    torch.Tensor
        Distorted normalised coordinates, shape ``(..., xy)``.
    """
    return _distort(xy, _distortion_terms(distortion, -1), -1)


def _distortion_terms(distortion: torch.Tensor, dim: int) -> tuple[torch.Tensor, ...]:
    """``k1, k2, k3, (2 p1, 2 p2), (p2, p1)`` of ``(k1, k2, p1, p2, k3)`` on (kept) axis ``dim``."""
    return (distortion.narrow(dim, 0, 1), distortion.narrow(dim, 1, 1), distortion.narrow(dim, 4, 1),
            2 * distortion.narrow(dim, 2, 2), distortion.narrow(dim, 2, 2).flip(dim))


def _distort(xy: torch.Tensor, terms: tuple[torch.Tensor, ...], dim: int,
             radius_mask: torch.Tensor | None = None) -> torch.Tensor:
    """The distortion polynomial on ``xy`` with x, y on axis ``dim`` (a new array); ``terms``
    from :func:`_distortion_terms`; ``radius_mask`` (0 or NaN, shaped like ``r2``) adds NaNs."""
    k1, k2, k3, tangential_doubled, tangential_swapped = terms
    squares = xy * xy
    r2 = squares.narrow(dim, 0, 1) + squares.narrow(dim, 1, 1)
    if radius_mask is not None:
        r2 = r2.add_(radius_mask)
    radial = torch.addcmul(k1, r2, torch.addcmul(k2, r2, k3))
    radial = torch.addcmul(r2.new_ones(()), r2, radial)  # 1 + r2 (k1 + r2 (k2 + r2 k3))
    # x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2),  y_d = y radial + 2 p2 x y + p1 (r2 + 2 y^2)
    distorted = torch.add(r2, squares, alpha=2.0).mul_(tangential_swapped)
    distorted = distorted.addcmul_(xy.narrow(dim, 0, 1) * xy.narrow(dim, 1, 1), tangential_doubled)
    return distorted.addcmul_(xy, radial)


def _distortion_jacobian(xy: torch.Tensor, distortion: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entries of d(x_d, y_d)/d(x, y), which is symmetric: (dxd/dx, dxd/dy = dyd/dx, dyd/dy)."""
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, p1, p2, k3 = distortion.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    radial_slope = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    dxd_dx = radial + 2 * x * x * radial_slope + 2 * p1 * y + 6 * p2 * x
    mixed = 2 * x * y * radial_slope + 2 * p1 * x + 2 * p2 * y
    dyd_dy = radial + 2 * y * y * radial_slope + 6 * p1 * y + 2 * p2 * x
    return dxd_dx, mixed, dyd_dy


def _tensors_for(cameras: CameraLike | CameraTensors, like: torch.Tensor) -> CameraTensors:
    if isinstance(cameras, Camera):
        cameras = CameraSet.create([cameras])
    if isinstance(cameras, CameraSet):
        return cameras.to_torch(like.dtype, like.device)
    if isinstance(cameras, CameraTensors):
        return cameras.to(like.dtype, like.device)
    raise TypeError(f"expected Camera, CameraSet or CameraTensors; got {type(cameras)}")


#: Points per chunk of :func:`project_torch`: the work arrays of one chunk stay in the CPU cache.
_PROJECTION_CHUNK = 16384


def _point_last(parameters: CameraTensors) -> tuple[torch.Tensor, ...]:
    """Camera parameters for :func:`_pinhole_last`: rotation rows ``(C * 3, 3)``, translation
    ``(C * 3, 1)``, focal length and principal point ``(C, 2, 1)``, distortion terms."""
    return (parameters.rotation.reshape(-1, 3), parameters.translation_mm.reshape(-1, 1),
            parameters.focal_px.unsqueeze(-1), parameters.principal_point_px.unsqueeze(-1),
            *_distortion_terms(parameters.distortion.unsqueeze(-1), -2))


def _pinhole_last(points_mm: torch.Tensor, constants: tuple[torch.Tensor, ...], exact: bool
                  ) -> tuple[torch.Tensor, ...]:
    """Project (S, 3) points with the point axis last: uv ``(C, 2, S)`` px (NaN behind a camera)
    and depth ``(C, S)`` mm; with ``exact`` also ``in_front``, the depth made safe to divide by
    and the normalised ``(C, 2, S)``, via ``torch.where`` (zero gradients behind a camera).
    Without (no autograd graph), the same uv come from dividing by the raw depth and, unless
    all depths are positive, adding ``0 * log(sign(depth))`` (0 in front, else NaN) to ``r2``:
    no slow boolean kernels."""
    rotation, translation, focal, principal = constants[:4]
    camera_frame = torch.addmm(translation, rotation, points_mm.t())
    camera_frame = camera_frame.view(len(rotation) // 3, 3, points_mm.shape[0])
    depth = camera_frame[:, 2:]
    if not exact:
        all_in_front = depth.numel() == 0 or bool(depth.min() > 0)
        behind = None if all_in_front else depth.sign().log_().mul_(0.0)
        distorted = _distort(camera_frame[:, :2] / depth, constants[4:], -2, behind)
        return distorted.mul_(focal).add_(principal), depth[:, 0]
    in_front = depth > 0
    safe_depth = torch.where(in_front, depth, 1.0)
    normalised = camera_frame[:, :2] / safe_depth
    uv = _distort(normalised, constants[4:], -2).mul_(focal).add_(principal)
    return (torch.where(in_front, uv, float("nan")), depth[:, 0], in_front[:, 0],
            safe_depth[:, 0], normalised)


def _pinhole(points_mm: torch.Tensor, parameters: CameraTensors
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(uv px NaN behind, depth mm, in front, depth made safe to divide by, normalised xy),
    shaped ``(..., camera, xy)`` and ``(..., camera)``, differentiable (one chunk)."""
    outputs = _pinhole_last(points_mm.reshape(-1, 3), _point_last(parameters), exact=True)
    return tuple(transpose_into(x, x.new_empty(points_mm.shape[:-1] + x.shape[:-1]))
                 for x in outputs)


def project_torch(points_mm: torch.Tensor,
                  cameras: CameraLike | CameraTensors) -> TorchProjection:
    """Project world points into all cameras at once; differentiable, batched.

    Parameters
    ----------
    points_mm
        World points, shape ``(..., xyz)``, mm, floating point (float64 recommended).
    cameras
        A :class:`CameraSet`, a :class:`CameraTensors` (whose tensors may require grad), or a
        single :class:`Camera` (then the camera axis is dropped from the outputs).

    Returns
    -------
    TorchProjection
        ``uv_px`` of shape ``(..., camera, xy)`` px and ``depth_mm`` (camera-frame Z) of shape
        ``(..., camera)`` mm. Points with depth <= 0 (behind a camera) project to NaN; their
        gradients are zero (not NaN) if the NaNs are masked out with ``torch.where`` or
        boolean indexing before reducing.

    Notes
    -----
    Points go in chunks of ``_PROJECTION_CHUNK`` with the point axis last (one matrix product
    to the camera frames, elementwise work on contiguous arrays), transposed into the outputs.
    """
    if not points_mm.is_floating_point():
        raise TypeError(f"points_mm must be a floating-point tensor; got {points_mm.dtype}")
    parameters = _tensors_for(cameras, points_mm)
    constants = _point_last(parameters)
    exact = torch.is_grad_enabled() and (points_mm.requires_grad or any(
        getattr(parameters, name).requires_grad for name in _STACKED_FIELDS))
    flat, count = points_mm.reshape(-1, 3), parameters.rotation.shape[0]
    uv = depth = None
    for start in range(0, max(flat.shape[0], 1), _PROJECTION_CHUNK):
        stop = start + _PROJECTION_CHUNK
        chunk_uv, chunk_depth = _pinhole_last(flat[start:stop], constants, exact)[:2]
        if uv is None:
            uv = chunk_uv.new_empty(points_mm.shape[:-1] + (count, 2))
            depth = chunk_depth.new_empty(points_mm.shape[:-1] + (count,))
        transpose_into(chunk_uv, uv.view(-1, count, 2)[start:stop])
        transpose_into(chunk_depth, depth.view(-1, count)[start:stop])
    if isinstance(cameras, Camera):
        return TorchProjection(uv[..., 0, :], depth[..., 0])
    return TorchProjection(uv, depth)


def project_with_jacobian_torch(points_mm: torch.Tensor, cameras: CameraSet | CameraTensors
                                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project world points into all cameras, with the analytic Jacobian d uv / d X.

    Parameters
    ----------
    points_mm
        World points, shape ``(..., xyz)``, mm.
    cameras
        The cameras (fixed: no derivatives with respect to them).

    Returns
    -------
    uv_px : torch.Tensor
        ``(..., camera, xy)`` px, NaN behind a camera (as :func:`project_torch`).
    jacobian : torch.Tensor
        ``(..., camera, xy, xyz)`` px per mm, 0 behind a camera.
    depth_mm : torch.Tensor
        ``(..., camera)`` camera-frame Z, mm.
    """
    parameters = _tensors_for(cameras, points_mm)
    uv, depth, in_front, safe_depth, normalised = _pinhole(points_mm, parameters)
    # d x_n / d X_c = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
    inv = 1.0 / safe_depth
    zero = torch.zeros_like(inv)
    dn_dc = torch.stack([torch.stack([inv, zero, -normalised[..., 0] * inv], -1),
                         torch.stack([zero, inv, -normalised[..., 1] * inv], -1)], -2)
    a, b, d = _distortion_jacobian(normalised, parameters.distortion)
    dd_dn = torch.stack([torch.stack([a, b], -1), torch.stack([b, d], -1)], -2)
    jac = parameters.focal_px[..., :, None] * (dd_dn @ dn_dc) @ parameters.rotation
    jac = torch.where(in_front[..., None, None], jac, torch.zeros_like(jac))
    return uv, jac, depth


def _float_array(values: ArrayLike, field_name: str, trailing_axes: dict[str, int]) -> np.ndarray:
    """``values`` as float64 whose last axes have the given lengths, else InputDataError."""
    shape = tuple(trailing_axes.values())
    axes_doc = f"(..., {', '.join(trailing_axes)}) = (..., {', '.join(map(str, shape))})"
    try:
        array = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputDataError(f"{field_name} must be a numeric array of shape {axes_doc}") from error
    if array.ndim < len(shape) or array.shape[array.ndim - len(shape):] != shape:
        raise InputDataError(f"{field_name} must have shape {axes_doc}; got {array.shape}")
    return array


def _image_axes(cameras: CameraLike) -> dict[str, int]:
    return {"xy": 2} if isinstance(cameras, Camera) else {"camera": len(cameras), "xy": 2}


def project(points_mm: ArrayLike, cameras: CameraLike, *,
            return_depth: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Project world points into cameras (numpy wrapper of :func:`project_torch`).

    Parameters
    ----------
    points_mm
        Shape ``(..., xyz)``, mm; NaN points project to NaN.
    cameras
        A :class:`CameraSet`, or one :class:`Camera` (no camera axis in the outputs).
    return_depth
        Also return the camera-frame depth.

    Returns
    -------
    uv_px : numpy.ndarray
        Shape ``(..., camera, xy)``, px; NaN for points behind a camera (depth <= 0).
    depth_mm : numpy.ndarray
        Only with ``return_depth``: camera-frame Z_c, shape ``(..., camera)``, mm.

    Raises
    ------
    InputDataError
        If ``points_mm`` is not numeric with a last axis of length 3.
    """
    points = _float_array(points_mm, "points_mm", {"xyz": 3})
    with torch.no_grad():
        result = project_torch(torch.from_numpy(points), cameras)
    uv = result.uv_px.numpy()
    return (uv, result.depth_mm.numpy()) if return_depth else uv


# --------------------------------------------------------------------------- undistortion


def radial_fold_radius_squared(distortion: ArrayLike) -> float:
    """Squared normalised radius where the radial distortion first folds back.

    Beyond it, ``r_d = r (1 + k1 r2 + k2 r2**2 + k3 r2**3)`` decreases with ``r``: points
    there are outside the lens model's valid field of view, yet can project back into the
    image (as in OpenCV). It is the smallest positive root ``r2`` of
    ``1 + 3 k1 r2 + 5 k2 r2**2 + 7 k3 r2**3``.

    Returns ``r2`` (dimensionless) for ``distortion`` = ``(k1, k2, p1, p2, k3)``, or ``inf``
    if the radial distortion never folds.
    """
    k1, k2, _, _, k3 = np.asarray(distortion, dtype=np.float64)
    roots = np.roots([7 * k3, 5 * k2, 3 * k1, 1.0])  # np.roots drops leading zeros
    positive = [root.real for root in roots if abs(root.imag) < 1e-12 * max(1.0, abs(root))
                and root.real > 0]
    return min(positive, default=float("inf"))


def _undistort_normalised_torch(distorted: torch.Tensor, distortion: torch.Tensor,
                                fold_radius_squared: torch.Tensor, max_iterations: int,
                                tolerance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert the distortion by Newton's method with the analytic 2x2 Jacobian.

    Returns the ideal normalised coordinates (NaN where not solved) and a bool mask of
    finite inputs that failed: no convergence within ``max_iterations``, or a solution
    outside the invertible region (Jacobian not positive definite, or radius beyond
    ``fold_radius_squared``), where the pixel has no physical preimage.
    """
    finite = torch.isfinite(distorted).all(-1)
    target = torch.where(finite[..., None], distorted, torch.zeros_like(distorted))
    solution = target.clone()
    converged = ~finite
    for _ in range(max_iterations):
        if bool(converged.all()):
            break
        residual = distort_normalised_torch(solution, distortion) - target
        dxd_dx, mixed, dyd_dy = _distortion_jacobian(solution, distortion)
        determinant = dxd_dx * dyd_dy - mixed * mixed
        step = torch.stack([dyd_dy * residual[..., 0] - mixed * residual[..., 1],
                            dxd_dx * residual[..., 1] - mixed * residual[..., 0]], -1) \
            / determinant[..., None]
        solution = torch.where(converged[..., None], solution, solution - step)
        converged = converged | (step.abs().amax(-1) <= tolerance)
    dxd_dx, mixed, dyd_dy = _distortion_jacobian(solution, distortion)
    jacobian_positive_definite = (dxd_dx > 0) & (dxd_dx * dyd_dy - mixed * mixed > 0)
    inside_fold = (solution * solution).sum(-1) < fold_radius_squared
    solved = finite & converged & jacobian_positive_definite & inside_fold \
        & torch.isfinite(solution).all(-1)
    solution = torch.where(solved[..., None], solution, torch.full_like(solution, float("nan")))
    return solution, finite & ~solved


def undistort_points(uv_px: ArrayLike, cameras: CameraLike, *,
                     max_iterations: int = UNDISTORT_MAX_ITERATIONS,
                     tolerance: float = UNDISTORT_TOLERANCE) -> np.ndarray:
    """Exact inverse of the distortion: observed pixels to ideal normalised coordinates.

    Solves ``distort(x, y) = ((u - cx)/fx, (v - cy)/fy)`` per point by Newton's method with
    the analytic Jacobian, starting from the distorted point, until the Newton step is below
    ``tolerance``. Points that do not converge, or converge where the distortion folds back
    (no physical preimage), come out NaN and are reported in one logged warning per camera.

    Parameters
    ----------
    uv_px
        Observed (distorted) image points, px: shape ``(..., camera, xy)`` for a
        :class:`CameraSet`, ``(..., xy)`` for one :class:`Camera`. NaN means missing and
        gives NaN without a warning.
    cameras
        The camera set or single camera the points were observed in.
    max_iterations
        Newton iteration cap.
    tolerance
        Stop once a point's Newton step is at most this (normalised units).

    Returns
    -------
    numpy.ndarray
        Ideal normalised coordinates ``(X_c/Z_c, Y_c/Z_c)``, same shape as ``uv_px``.

    Raises
    ------
    InputDataError
        If ``uv_px`` has the wrong trailing shape.
    """
    uv = _float_array(uv_px, "uv_px", _image_axes(cameras))
    single = isinstance(cameras, Camera)
    camera_set = CameraSet.create([cameras]) if isinstance(cameras, Camera) else cameras
    uv_tensor = torch.from_numpy(uv[..., None, :] if single else uv)
    parameters = camera_set.to_torch()
    with torch.no_grad():
        distorted = (uv_tensor - parameters.principal_point_px) / parameters.focal_px
        fold = torch.tensor([radial_fold_radius_squared(camera.distortion)
                             for camera in camera_set], dtype=torch.float64)
        solution, failed = _undistort_normalised_torch(distorted, parameters.distortion, fold,
                                                       max_iterations, tolerance)
    failures = failed.reshape(-1, len(camera_set)).sum(0)
    for camera, count in zip(camera_set, failures.tolist(), strict=True):
        if count:
            logger.warning(
                "undistortion failed for %d of %d points of camera %r (no convergence within "
                "%d Newton iterations to %.1e, or outside the region where the distortion is "
                "invertible); they are NaN", count, failed.numel() // len(camera_set),
                camera.name, max_iterations, tolerance)
    result = solution.numpy()
    return result[..., 0, :] if single else result


def undistort_points_px(uv_px: ArrayLike, cameras: CameraLike, *,
                        max_iterations: int = UNDISTORT_MAX_ITERATIONS,
                        tolerance: float = UNDISTORT_TOLERANCE) -> np.ndarray:
    """Observed pixels to pixels of the ideal (distortion-free) pinhole with the same K.

    :func:`undistort_points` followed by ``u = fx x + cx, v = fy y + cy`` (as
    ``cv2.undistortPoints`` with ``P = K``); same shape as ``uv_px``, px, NaN where that is.
    """
    normalised = undistort_points(uv_px, cameras, max_iterations=max_iterations,
                                  tolerance=tolerance)
    return normalised * cameras.focal_px + cameras.principal_point_px
