"""The pinhole camera of the cart frames, and how its geometry maps onto the floor plane.

OpenCV's camera frame: x right, y down, z forward (the optical axis). The floor plane
of carttrack has headings counter-clockwise from +x (:mod:`carttrack.angles`).
For two views r (reference) and q (query), ``cv2.recoverPose(E, pts_r, pts_q)`` gives
``R, t`` with ``X_q = R X_r + t``; from them:

* the *raw yaw* ``atan2(R[2, 0], R[2, 2])``: the angle of q's optical axis seen in r's
  camera frame, in the camera's x-z plane;
* the *raw bearing* ``atan2(C_x, C_z)`` of q's camera centre ``C = -R^T t`` in r's frame.

On the floor, ``heading_q - heading_r = yaw_sign * raw yaw`` and the direction from
r's position to q's is ``heading_r + lateral_sign * raw bearing``. For a right-handed
floor frame (z up) both signs are -1; a mirrored labelling flips both. They are not
assumed: :func:`carttrack.geometry.calibrate.calibrate_camera` fits the focal length
and both signs on consecutive frames of the labelled reference videos.

The intrinsics are given at 256x144 (the EgoCart frames); :meth:`PinholeCamera.scaled`
gives them for another image size.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

BASE_SIZE_WH = (256, 144)


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics (no distortion) at ``size_wh``; principal point at the centre
    unless given. ``yaw_sign`` / ``lateral_sign`` map camera angles onto the floor (see
    the module doc)."""

    focal_px: float = 140.0
    size_wh: tuple[int, int] = BASE_SIZE_WH
    cx_px: float | None = None
    cy_px: float | None = None
    yaw_sign: int = -1
    lateral_sign: int = -1
    calibrated: bool = False
    info: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        if not np.isfinite(self.focal_px) or self.focal_px <= 0:
            raise ValueError(f"focal_px must be positive, got {self.focal_px}")
        if self.yaw_sign not in (-1, 1) or self.lateral_sign not in (-1, 1):
            raise ValueError("yaw_sign and lateral_sign must be -1 or +1")
        object.__setattr__(self, "size_wh", (int(self.size_wh[0]), int(self.size_wh[1])))

    @property
    def principal_px(self) -> tuple[float, float]:
        w, h = self.size_wh
        return (w / 2.0 if self.cx_px is None else float(self.cx_px),
                h / 2.0 if self.cy_px is None else float(self.cy_px))

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix K."""
        cx, cy = self.principal_px
        return np.array([[self.focal_px, 0.0, cx], [0.0, self.focal_px, cy], [0.0, 0.0, 1.0]])

    @property
    def inverse_matrix(self) -> np.ndarray:
        cx, cy = self.principal_px
        f = self.focal_px
        return np.array([[1.0 / f, 0.0, -cx / f], [0.0, 1.0 / f, -cy / f], [0.0, 0.0, 1.0]])

    def scaled(self, size_wh: tuple[int, int]) -> "PinholeCamera":
        """The same camera for images resized to ``size_wh`` (square pixels: the focal
        length scales with the width, the principal point with each axis)."""
        sx = float(size_wh[0]) / self.size_wh[0]
        sy = float(size_wh[1]) / self.size_wh[1]
        cx, cy = self.principal_px
        return replace(self, focal_px=self.focal_px * sx, size_wh=tuple(size_wh), cx_px=cx * sx, cy_px=cy * sy)

    def with_(self, **kw) -> "PinholeCamera":
        return replace(self, **kw)

    def heading_change_rad(self, raw_yaw_rad):
        """heading_q - heading_r from the raw yaw (see the module doc)."""
        return self.yaw_sign * np.asarray(raw_yaw_rad, float)

    def floor_bearing_rad(self, ref_heading_rad, raw_bearing_rad):
        """Floor direction from the reference position towards the query camera."""
        return np.asarray(ref_heading_rad, float) + self.lateral_sign * np.asarray(raw_bearing_rad, float)


def raw_yaw_rad(R: np.ndarray) -> float:
    return float(np.arctan2(R[2, 0], R[2, 2]))


def raw_bearing_rad(R: np.ndarray, t: np.ndarray) -> float:
    c = -R.T @ np.asarray(t, float).reshape(3)
    return float(np.arctan2(c[0], c[2]))


def floor_to_camera(heading_rad: float) -> np.ndarray:
    """Rotation (3, 3) whose rows are the camera axes (x right, y down, z forward) in a
    right-handed floor frame (x, y on the floor, z up) for a camera facing ``heading_rad``
    (used by tests and synthetic views)."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return np.array([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]])
