"""Relative motion between consecutive frames: the odometry value object.

An :class:`Odometry` holds, for a sequence of ``N`` frames, what is known about the
cart's motion from frame ``i - 1`` to frame ``i`` (entry ``i``; entry 0 has no previous
frame and is always empty). It comes either from the images (visual odometry,
:mod:`carttrack.geometry.odometry`) or from the user (``odom_*`` columns of a
``carttrack smooth`` CSV: wheel odometry, an IMU), and travels with the
:class:`~carttrack.measurement.Measurements` it belongs to (``Measurements.odometry``),
so every tracker sees it through the same ``track(measurements)`` call.

Conventions (all in the body frame of the *earlier* pose ``i - 1``: x forward, y left;
angles counter-clockwise, radians, wrapped to (-pi, pi]):

* ``dtheta_rad`` (N,): heading change ``heading[i] - heading[i-1]``;
  ``sigma_theta_rad`` (N,) its standard deviation. NaN where unknown.
* ``dpos_m`` (N, 2): metric displacement (forward, left) in metres;
  ``sigma_xy_m`` (N,) its isotropic standard deviation. NaN where unknown (visual
  odometry measures it where the floor is seen, :mod:`carttrack.geometry.odometry`, and
  leaves it NaN elsewhere).
* ``dir_rad`` (N,): direction of the displacement, ``atan2(left, forward)``
  (0 = straight ahead, pi = backwards), without its length; ``sigma_dir_rad`` (N,) its
  standard deviation. NaN where unknown (no parallax: a standing cart; a time gap).
  Where ``dpos_m`` is known the direction is implied by it and ``dir_rad`` may be NaN.

``source`` says where it comes from: ``"visual"`` (:mod:`carttrack.geometry.odometry`),
``"file:NAME"`` (a ``smooth`` CSV), ... ``xy_sigma_holds_jitter`` says whether
``sigma_xy_m`` was calibrated against labelled steps, so that it already holds the
labels' frame-to-frame jitter (the visual metric step: its sigma is fitted on the
reference videos' labelled steps); it is set by whoever made the sigma. The smoothers
add the motion model's ``jitter_sigma_m`` only to the displacements without it
(:mod:`carttrack.trackers.motion`).

A step may carry any subset: rotation only (a gyro, or a standing cart seen by the
camera), rotation and direction (visual odometry), rotation and displacement (wheel
odometry), or nothing (a time gap, a failed match). A tracker uses what a step has and
falls back to its motion model for the rest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .angles import wrap_rad


@dataclass(frozen=True)
class Odometry:
    dtheta_rad: np.ndarray       # (N,)
    sigma_theta_rad: np.ndarray  # (N,)
    dpos_m: np.ndarray           # (N, 2)
    sigma_xy_m: np.ndarray       # (N,)
    dir_rad: np.ndarray          # (N,)
    sigma_dir_rad: np.ndarray    # (N,)
    source: str = ""
    xy_sigma_holds_jitter: bool = False  # sigma_xy_m was calibrated against labelled steps (holds their jitter)

    def __post_init__(self):
        object.__setattr__(self, "xy_sigma_holds_jitter", bool(self.xy_sigma_holds_jitter))
        n = len(self.dtheta_rad)
        for nm, shape in (("dtheta_rad", (n,)), ("sigma_theta_rad", (n,)), ("dpos_m", (n, 2)), ("sigma_xy_m", (n,)),
                          ("dir_rad", (n,)), ("sigma_dir_rad", (n,))):
            a = np.asarray(getattr(self, nm), float)
            if a.shape != shape:
                raise ValueError(f"odometry.{nm} has shape {a.shape}, expected {shape}")
            object.__setattr__(self, nm, a)
        object.__setattr__(self, "dtheta_rad", wrap_rad(self.dtheta_rad))
        object.__setattr__(self, "dir_rad", wrap_rad(self.dir_rad))
        if not np.array_equal(np.isfinite(self.dpos_m[:, 0]), np.isfinite(self.dpos_m[:, 1])):
            raise ValueError("odometry.dpos_m: forward and left must be known together")
        for value, sigma, what in ((self.dtheta_rad, self.sigma_theta_rad, "theta"),
                                   (self.dpos_m[:, 0], self.sigma_xy_m, "xy"),
                                   (self.dir_rad, self.sigma_dir_rad, "dir")):
            known = np.isfinite(value)
            bad = known & ~(np.isfinite(sigma) & (sigma > 0))
            if bad.any():
                raise ValueError(f"odometry step {int(np.flatnonzero(bad)[0])}: a known {what} needs a finite "
                                 f"sigma > 0")
        if n and (np.isfinite(self.dtheta_rad[0]) or np.isfinite(self.dpos_m[0, 0]) or np.isfinite(self.dir_rad[0])):
            raise ValueError("odometry step 0 has no previous frame and must be empty")

    def __len__(self) -> int:
        return len(self.dtheta_rad)

    @classmethod
    def empty(cls, n: int, source: str = "") -> "Odometry":
        nan = np.full(n, np.nan)
        return cls(nan.copy(), nan.copy(), np.full((n, 2), np.nan), nan.copy(), nan.copy(), nan.copy(), source)

    @property
    def has_rotation(self) -> np.ndarray:
        return np.isfinite(self.dtheta_rad)

    @property
    def has_displacement(self) -> np.ndarray:
        return np.isfinite(self.dpos_m[:, 0])

    @property
    def has_direction(self) -> np.ndarray:
        return np.isfinite(self.dir_rad)

    def check(self, n: int) -> None:
        if len(self) != n:
            raise ValueError(f"odometry has {len(self)} steps, expected {n} (one per frame)")
