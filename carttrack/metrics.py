"""Error metrics: per-frame pose errors, their statistics (:class:`ErrorStats`), the
paper's Eq. (1) distance and its lower-bound analysis (Table I), and the plausibility of
a trajectory without ground truth (implied speeds).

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

from .angles import angle_diff_rad
from .data import Video
from .errors import DataError
from .measurement import Trajectory

ALPHAS = tuple(round(0.1 * i, 1) for i in range(11))
FAR_M = 2.0  # ErrorStats.frac_pos_over_2m counts frames whose position error exceeds this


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


@dataclass(frozen=True)
class ErrorStats:
    """Error statistics of a set of frames: position errors in metres, orientation errors
    in degrees; ``frac_pos_over_2m`` the share of frames more than :data:`FAR_M` off."""

    frames: int
    pos_mean_m: float
    pos_median_m: float
    pos_p95_m: float
    pos_max_m: float
    ori_mean_deg: float
    ori_median_deg: float
    frac_pos_over_2m: float

    @classmethod
    def from_errors(cls, pos_err_m: np.ndarray, ori_err_deg: np.ndarray) -> "ErrorStats":
        pe, oe = np.asarray(pos_err_m, float), np.asarray(ori_err_deg, float)
        return cls(int(len(pe)), float(pe.mean()), float(np.median(pe)), float(np.percentile(pe, 95)),
                   float(pe.max()), float(oe.mean()), float(np.median(oe)), float(np.mean(pe > FAR_M)))

    def summary(self) -> str:
        """One line for the console."""
        return (f"frames={self.frames} pos err mean={self.pos_mean_m:.3f} m median={self.pos_median_m:.3f} m "
                f"p95={self.pos_p95_m:.3f} m max={self.pos_max_m:.3f} m | ori err mean={self.ori_mean_deg:.2f} deg "
                f"median={self.ori_median_deg:.2f} deg | >2 m: {100 * self.frac_pos_over_2m:.2f}%")


def frame_errors(traj: Trajectory, video: Video) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame position (m) and orientation (deg) errors; frames matched by name."""
    if not video.labelled:
        raise DataError(f"video {video.video_id}", "has no labels to evaluate against")
    if list(traj.names) != list(video.names):
        raise ValueError("trajectory frames differ from the video's frames")
    return (position_error_m(traj.pos_m, video.pos_m),
            orientation_error_deg(traj.heading_rad, video.heading_rad))


def error_stats(traj: Trajectory, video: Video) -> ErrorStats:
    return ErrorStats.from_errors(*frame_errors(traj, video))


def implied_speeds_mps(traj: Trajectory) -> np.ndarray:
    """Speed implied by each consecutive frame pair with dt > 0 (m/s)."""
    t = np.asarray(traj.t_s, float)
    if len(t) < 2:
        return np.zeros(0)
    dt = np.diff(t)
    d = np.hypot(*np.diff(np.asarray(traj.pos_m, float), axis=0).T)
    ok = dt > 0
    return d[ok] / dt[ok]


def implausible_speed_fraction(traj: Trajectory, max_speed_mps: float = 2.0) -> float:
    """Share of consecutive frame pairs (dt > 0) whose implied speed exceeds
    ``max_speed_mps`` (a pushed cart rarely passes 1.5 m/s); 0.0 with fewer than two
    such pairs' worth of frames."""
    s = implied_speeds_mps(traj)
    return float(np.mean(s > max_speed_mps)) if len(s) else 0.0
