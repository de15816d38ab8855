"""Rigid transforms (SE3, named `dst_T_src` by convention), pinhole intrinsics and yaw/quaternion helpers.

A transform `city_T_ego` maps points from the ego frame into the city frame:
`p_city = R @ p_ego + t`. Rotations are checked (orthonormal, det +1) whenever a transform is built,
so an invalid pose is rejected at the boundary where it enters the system. `PinholeIntrinsics` is the
one camera-calibration type of every layer (data, world generator, services, vehicle SDK).

Quaternions are unit and scalar first (w, x, y, z), as in AV2's feathers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF32, NDArrayF64

ROTATION_TOLERANCE = 1e-6


def validate_rotation(rotation: NDArrayF64, field_name: str = "rotation") -> None:
    """Raise `InvalidArgument` unless `rotation` is a finite 3x3 matrix with R^T R = I and det R = +1.

    Args:
        rotation: candidate rotation matrix.
        field_name: name used in the error message.
    """
    if rotation.shape != (3, 3):
        raise InvalidArgument(field_name, f"expected shape (3, 3), got {rotation.shape}")
    if not np.all(np.isfinite(rotation)):
        raise InvalidArgument(field_name, "contains NaN or infinite values")
    gram_error = float(np.max(np.abs(rotation.T @ rotation - np.eye(3))))
    if gram_error > ROTATION_TOLERANCE:
        raise InvalidArgument(field_name, f"not orthonormal (max |R^T R - I| = {gram_error:.3g})")
    det = float(np.linalg.det(rotation))
    if det < 0:
        raise InvalidArgument(field_name, f"determinant {det:.6f} < 0 (a reflection, not a rotation)")


@dataclass(frozen=True, eq=False)
class SE3:
    """A rigid transform `dst_T_src`; immutable and validated on construction.

    Attributes:
        rotation: (3, 3) rotation matrix, float64, read-only.
        translation: (3,) translation in metres, float64, read-only.
    """

    rotation: NDArrayF64
    translation: NDArrayF64
    _field: str = field(default="pose", repr=False)

    def __post_init__(self) -> None:
        rotation = np.array(self.rotation, dtype=np.float64)
        translation = np.array(self.translation, dtype=np.float64).reshape(-1)
        validate_rotation(rotation, f"{self._field}.rotation")
        if translation.shape != (3,):
            raise InvalidArgument(f"{self._field}.translation", f"expected 3 values, got {translation.size}")
        if not np.all(np.isfinite(translation)):
            raise InvalidArgument(f"{self._field}.translation", "contains NaN or infinite values")
        rotation.setflags(write=False)
        translation.setflags(write=False)
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation", translation)

    @classmethod
    def identity(cls) -> SE3:
        """The identity transform."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: NDArrayF64, field_name: str = "pose") -> SE3:
        """Build from a (4, 4) homogeneous matrix whose last row must be [0, 0, 0, 1]."""
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise InvalidArgument(field_name, f"expected a (4, 4) matrix, got {matrix.shape}")
        if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]):
            raise InvalidArgument(field_name, "last row of a homogeneous transform must be [0, 0, 0, 1]")
        return cls(matrix[:3, :3], matrix[:3, 3], field_name)

    @classmethod
    def from_quaternion(
        cls, qw: float, qx: float, qy: float, qz: float, translation: NDArrayF64, field_name: str = "pose"
    ) -> SE3:
        """Build from a unit quaternion (scalar first, as in AV2's feathers) and a translation.

        The quaternion must have unit norm within 1e-3; it is then normalised exactly.
        """
        q = np.array([qw, qx, qy, qz], dtype=np.float64)
        if not np.all(np.isfinite(q)):
            raise InvalidArgument(f"{field_name}.quaternion", "contains NaN or infinite values")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise InvalidArgument(f"{field_name}.quaternion", f"norm {norm:.6f} is not 1")
        w, x, y, z = q / norm
        rotation = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        return cls(rotation, np.asarray(translation, dtype=np.float64), field_name)

    @classmethod
    def from_yaw(cls, yaw_rad: float, translation: NDArrayF64) -> SE3:
        """A rotation about +z by `yaw_rad` followed by `translation`."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return cls(rotation, np.asarray(translation, dtype=np.float64))

    def as_matrix(self) -> NDArrayF64:
        """The (4, 4) homogeneous matrix."""
        matrix = np.eye(4)
        matrix[:3, :3] = self.rotation
        matrix[:3, 3] = self.translation
        return matrix

    def as_quaternion(self) -> tuple[float, float, float, float]:
        """The rotation as a unit quaternion (qw, qx, qy, qz) with qw >= 0."""
        r = self.rotation
        trace = float(np.trace(r))
        if trace > 0:
            s = 2.0 * math.sqrt(trace + 1.0)
            q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
        else:
            s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
        qw, qx, qy, qz = (float(v) for v in q)
        if qw < 0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        return qw, qx, qy, qz

    @property
    def yaw_rad(self) -> float:
        """Heading of the x axis in the xy plane of the destination frame."""
        return math.atan2(float(self.rotation[1, 0]), float(self.rotation[0, 0]))

    def inverse(self) -> SE3:
        """`src_T_dst` for this `dst_T_src`."""
        rotation_t = self.rotation.T
        return SE3(rotation_t, -(rotation_t @ self.translation))

    def compose(self, other: SE3) -> SE3:
        """`a_T_c = a_T_b.compose(b_T_c)`."""
        return SE3(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def __matmul__(self, other: SE3) -> SE3:
        return self.compose(other)

    def transform_points(self, points: NDArrayF64 | NDArrayF32) -> NDArrayF64:
        """Apply to (N, 3) points; returns float64 (N, 3)."""
        array = np.asarray(points)
        if array.ndim != 2 or array.shape[1] != 3:
            raise InvalidArgument("points", f"expected shape (N, 3), got {array.shape}")
        out: NDArrayF64 = array.astype(np.float64) @ self.rotation.T + self.translation
        return out


def transform_points_f32(dst_T_src: SE3, points: NDArrayF32, out: NDArrayF32 | None = None) -> NDArrayF32:
    """Apply a transform to float32 (N, 3) points with a fixed, documented arithmetic.

    Each output coordinate is computed in float64 as `((R[i,0]*x + R[i,1]*y) + R[i,2]*z) + t[i]`, one
    operation at a time, then rounded to float32. Unlike a BLAS matmul, whose summation order depends on
    the kernel and the array shape, this gives bit-identical results on every machine and for every
    batch size, so a client cropping locally gets exactly what the service returns. The loop is compiled
    (`priormap.point_kernels`): one pass over the points.

    Args:
        dst_T_src: the transform.
        points: (N, 3) float32 points in the source frame.
        out: where to write the result ((N, 3) float32, C-contiguous; may be `points` itself); a new array
            when None.

    Returns:
        (N, 3) float32 points in the destination frame (`out` when given).
    """
    from priormap.point_kernels import NO_MASK, gather_transform  # numba loads on the first transform

    if points.ndim != 2 or points.shape[1] != 3 or points.dtype != np.float32:
        raise InvalidArgument("points", f"expected (N, 3) float32, got {points.shape} {points.dtype}")
    if out is None:
        out = np.empty(points.shape, dtype=np.float32)
    elif out.shape != points.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        got = f"{out.shape} {out.dtype}"
        raise InvalidArgument("out", f"expected {points.shape} float32 C-contiguous, got {got}")
    flat = np.ascontiguousarray(points).reshape(-1)
    r, t = dst_T_src.rotation, dst_T_src.translation
    gather_transform(flat, 0, len(points), NO_MASK, r, t, out.reshape(-1), 0)
    return out


@dataclass(frozen=True)
class PinholeIntrinsics:
    """Pinhole intrinsics of one camera (zero skew), with the image size they belong to.

    Attributes:
        fx_px: focal length along u.
        fy_px: focal length along v.
        cx_px: principal point u.
        cy_px: principal point v.
        width_px: image width.
        height_px: image height.
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise InvalidArgument(name, "must be finite")
            object.__setattr__(self, name, value)
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise InvalidArgument("fx_px", f"focal lengths must be positive, got {self.fx_px}, {self.fy_px}")
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise InvalidArgument(
                "width_px", f"image size must be positive, got {self.width_px}x{self.height_px}"
            )
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))

    @property
    def K(self) -> NDArrayF64:  # noqa: N802  (camera matrix K, standard notation)
        """The (3, 3) camera matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def resized_cropped(
        self, scale_x: float, scale_y: float, *, crop_x_px: int, crop_y_px: int, width_px: int, height_px: int
    ) -> PinholeIntrinsics:
        """Intrinsics after resizing the image by (scale_x, scale_y), then cropping at (crop_x_px, crop_y_px).

        Pixel coordinates are continuous, pixel (i, j) covering [i, i + 1) x [j, j + 1), so a point at
        (u, v) moves to (u * scale_x - crop_x_px, v * scale_y - crop_y_px).
        """
        return PinholeIntrinsics(
            fx_px=self.fx_px * scale_x,
            fy_px=self.fy_px * scale_y,
            cx_px=self.cx_px * scale_x - crop_x_px,
            cy_px=self.cy_px * scale_y - crop_y_px,
            width_px=width_px,
            height_px=height_px,
        )


def yaw_from_quaternions(q_wxyz: NDArrayF64) -> NDArrayF64:
    """Heading about +z of (M, 4) unit quaternions (scalar first): atan2(R[1, 0], R[0, 0]).

    Args:
        q_wxyz: (M, 4) unit quaternions (qw, qx, qy, qz).

    Returns:
        (M,) headings in (-pi, pi].
    """
    w, x, y, z = q_wxyz[:, 0], q_wxyz[:, 1], q_wxyz[:, 2], q_wxyz[:, 3]
    yaw: NDArrayF64 = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return yaw


def yaw_to_quaternions(yaw_rad: NDArrayF64) -> NDArrayF64:
    """(M,) headings about +z to (M, 4) unit quaternions (qw, qx, qy, qz), a rotation about z only.

    Args:
        yaw_rad: (M,) headings.

    Returns:
        (M, 4) quaternions with qx = qy = 0.
    """
    half = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    zeros = np.zeros_like(half)
    q: NDArrayF64 = np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)
    return q
