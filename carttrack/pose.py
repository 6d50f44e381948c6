"""3-DOF pose maths: errors, the paper's Eq. (1) distance and its lower-bound analysis.

Conventions: positions ``pos_m`` are (x, y) in metres on the floor plane, headings
``heading_rad`` in radians (see :mod:`carttrack.angles`).

Eq. (1) of EgoCart combines the two errors as ``d = alpha * d_p + (1 - alpha) * d_o``
with ``d_p`` in metres and ``d_o`` in **radians**, as the paper defines it: its Table I
(optimal nearest neighbour, ``../shared/egocart/PAPER.md``) has the shape of radians
(alpha = 0.1 already gives 0.32 m / 1.73 deg), not of degrees (with degrees one degree
would weigh as much as one metre at alpha = 0.5). Errors are *reported* in metres and
degrees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .angles import angle_diff_rad, heading_from_uv, wrap_rad

ALPHAS = tuple(round(0.1 * i, 1) for i in range(11))


@dataclass(frozen=True)
class Pose2D:
    """A 3-DOF cart pose on the floor plane."""

    x_m: float
    y_m: float
    heading_rad: float

    def __post_init__(self):
        object.__setattr__(self, "heading_rad", float(wrap_rad(self.heading_rad)))

    @property
    def pos_m(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m])

    @property
    def uv(self) -> tuple[float, float]:
        return float(np.cos(self.heading_rad)), float(np.sin(self.heading_rad))

    @classmethod
    def from_uv(cls, x_m: float, y_m: float, u: float, v: float) -> "Pose2D":
        return cls(float(x_m), float(y_m), float(heading_from_uv(u, v)))


def position_error_m(pos_a_m, pos_b_m) -> np.ndarray:
    """Euclidean distance(s) between positions, (..., 2) arrays, in metres."""
    d = np.asarray(pos_a_m, dtype=float) - np.asarray(pos_b_m, dtype=float)
    return np.hypot(d[..., 0], d[..., 1])


def orientation_error_deg(heading_a_rad, heading_b_rad) -> np.ndarray:
    """Absolute wrapped heading difference(s), in degrees, in [0, 180]."""
    return np.abs(np.degrees(angle_diff_rad(heading_a_rad, heading_b_rad)))


def orientation_error_rad(heading_a_rad, heading_b_rad) -> np.ndarray:
    """Absolute wrapped heading difference(s), in radians, in [0, pi]."""
    return np.abs(angle_diff_rad(heading_a_rad, heading_b_rad))


def eq1_distance(d_p_m, d_o_rad, alpha: float):
    """The paper's Eq. (1): d = alpha * d_p + (1 - alpha) * d_o (metres, radians)."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    return alpha * np.asarray(d_p_m) + (1.0 - alpha) * np.asarray(d_o_rad)


@dataclass(frozen=True)
class LowerBoundRow:
    alpha: float
    mean_pos_err_m: float
    mean_ori_err_deg: float
    median_pos_err_m: float
    median_ori_err_deg: float


def lower_bound_errors(query_pos_m, query_heading_rad, ref_pos_m, ref_heading_rad,
                       alphas=ALPHAS, chunk: int = 512) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """Per-frame errors of the *optimal* nearest neighbour among the reference poses.

    For every query pose and every alpha, the reference pose that minimises Eq. (1)
    (d_o in radians) against the true query pose is taken as the estimate; this bounds what any 1-NN
    retrieval over these references can reach. Returns alpha -> (pos err m, ori err deg).
    """
    qp = np.asarray(query_pos_m, float)
    qh = np.asarray(query_heading_rad, float)
    rp = np.asarray(ref_pos_m, float)
    rh = np.asarray(ref_heading_rad, float)
    out = {a: (np.empty(len(qp)), np.empty(len(qp))) for a in alphas}
    for s in range(0, len(qp), chunk):
        dp = position_error_m(qp[s:s + chunk, None, :], rp[None, :, :])
        do = orientation_error_rad(qh[s:s + chunk, None], rh[None, :])
        rows = np.arange(dp.shape[0])
        for a in alphas:
            j = np.argmin(eq1_distance(dp, do, a), axis=1)
            out[a][0][s:s + chunk] = dp[rows, j]
            out[a][1][s:s + chunk] = np.degrees(do[rows, j])
    return out


def lower_bound_rows(errors: dict[float, tuple[np.ndarray, np.ndarray]]) -> list[LowerBoundRow]:
    """Table I rows from :func:`lower_bound_errors` (or several of them concatenated)."""
    return [LowerBoundRow(a, float(pe.mean()), float(oe.mean()), float(np.median(pe)), float(np.median(oe)))
            for a, (pe, oe) in errors.items()]


def lower_bound(query_pos_m, query_heading_rad, ref_pos_m, ref_heading_rad, alphas=ALPHAS) -> list[LowerBoundRow]:
    """Table I for one query set: see :func:`lower_bound_errors`."""
    return lower_bound_rows(lower_bound_errors(query_pos_m, query_heading_rad, ref_pos_m, ref_heading_rad, alphas))
