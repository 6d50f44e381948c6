"""Can the trackers' per-frame uncertainty be trusted? Measure it, and calibrate it.

Every tracker returns a per-frame (x_m, y_m, heading_rad) covariance. This module

* **measures** it against ground truth (:class:`CoverageStats`): for the position the
  squared Mahalanobis distance of the true position under the 2x2 position block
  (the position NEES, chi-square with 2 degrees of freedom when the covariance is
  right), for the heading the squared wrapped error over ``sigma_heading_rad**2``
  (chi-square with 1 degree of freedom); the share of frames inside the 68 % and 95 %
  ellipses / intervals (their coverage), the mean and median NEES, and the observed
  coverage at every level of :data:`RELIABILITY_LEVELS` (the reliability curve);
* **calibrates** it (:class:`CovarianceCalibration`): a post-step on the tracker's
  output ``Trajectory``, the same for every tracker::

      Sigma_pos' = pos_scale * Sigma_pos + pos_floor_m**2 * I
      sigma_heading'**2 = heading_scale * sigma_heading**2 + heading_floor_rad**2

  (the position-heading cross terms scaled by ``sqrt(pos_scale * heading_scale)``, so
  the 3x3 matrix stays positive semi-definite). The scale absorbs what makes a
  tracker over-confident by a factor (measurement errors correlated in time over tens
  of frames, counted as independent frames even after the fixed ``likelihood_power``
  tempering), the floor what does not shrink with more frames: a constant offset of a
  whole video's errors (on EgoCart the heading errors of a video are offset by up to
  1.5 deg, its labels' own bias against the other videos'; a biased data association).

  The position scale may depend on how well the track agrees with its own
  measurements (:func:`disagreement_m`: per frame, the median over +-3 frames of the
  distance from the tracked position to the nearest candidate of the localizer): a
  scale per bin of that disagreement (bins at quantiles of the reference runs'), so a
  stretch where the track has left every candidate (a wrong-aisle retrieval the tracker
  followed or fought) gets a wider ellipse than one sitting on its candidates. The
  number of bins (1: one scale for all frames) is chosen by leave-one-run-out inside
  the reference runs, so the query is not used for it either.

The fit (:func:`fit_covariance_calibration`) never sees the query: it runs the
tracker on the **calibration pairs** of the store context (each reference video
localized against the other reference videos, :func:`carttrack.protocol.calibration_pairs`),
each pair tracked by a tracker whose own measurement model and map were built from the
*other* pairs only (leave-one-video-out inside the reference set, so the pair is as
unseen as the query is). The floors are the root mean square of those runs' offsets
(each run's median error: the spread of the per-video offsets a query will have too);
the scales are picked on a grid so that the pooled coverage of the runs matches the
nominal levels of :data:`FIT_LEVELS` (least squares over the levels; among equally
good grid points the least inflation). Fits are kept
in memory and, with a cache folder, on disk, keyed by everything they depend on (the
tracker, its config file, the seed, the pairs' arrays and the package's source).

A **regressor** (PoseNet, the SVRs) has no calibration pairs: each would retrain it on
a sub-reference set. Its one free run is the **validation video**: the validation model
(trained without it) predicted it, and its residuals are stored with the model, so its
measurements are the labels plus those residuals. :func:`fit_validation_calibration`
tracks that video against the training videos' poses (with its visual odometry against
them, as a query's) and fits on that one run (floors fitted too, no disagreement bins).
"""
from __future__ import annotations

import hashlib
import json
import logging
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .angles import angle_diff_rad
from .cache import code_digest
from .measurement import Trajectory

log = logging.getLogger(__name__)

NOMINAL_LEVELS = (0.68, 0.95)            # the levels reported in the tables
FIT_LEVELS = (0.5, 0.68, 0.9, 0.95)      # the levels the calibration matches
RELIABILITY_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.68, 0.7, 0.8, 0.9, 0.95, 0.99)
POS_SCALE_GRID = tuple(float(x) for x in np.exp(np.linspace(np.log(0.25), np.log(400.0), 129)))
POS_FLOOR_GRID_M = tuple(float(x) for x in np.linspace(0.0, 1.5, 61))
HEADING_SCALE_GRID = POS_SCALE_GRID
HEADING_FLOOR_GRID_RAD = tuple(float(x) for x in np.radians(np.linspace(0.0, 10.0, 51)))
MAX_FIT_FRAMES = 8000   # frames used for a fit (evenly strided)
MIN_FIT_FRAMES = 50
MAX_POS_BINS = 5          # disagreement bins of the position scale tried by the fit (1: one scale)
DISAGREEMENT_HALF_WINDOW = 3   # frames on each side of the median of :func:`disagreement_m`
VERSION = 2


# --- measuring ------------------------------------------------------------------------

def _check_truth(traj: Trajectory, truth_pos_m, truth_heading_rad) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(truth_pos_m, float)
    h = np.asarray(truth_heading_rad, float)
    n = len(traj)
    if p.shape != (n, 2) or h.shape != (n,):
        raise ValueError(f"ground truth has shapes {p.shape}, {h.shape}; the trajectory has {n} frames "
                         f"(expected ({n}, 2), ({n},))")
    if traj.cov is None:
        raise ValueError(f"trajectory {traj.source or '(unnamed)'} has no covariance to check")
    bad = ~np.isfinite(traj.cov).all(axis=(1, 2))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"trajectory {traj.source or '(unnamed)'} frame {i} ({traj.names[i]}): "
                         "covariance is not finite")
    return p, h


def position_nees(pos_err_m: np.ndarray, cov_pos: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances e^T C^-1 e of (N, 2) errors under (N, 2, 2)
    covariances (inf where C is singular and e is not zero, 0 where both are)."""
    e = np.asarray(pos_err_m, float)
    c = np.asarray(cov_pos, float)
    a, b, d = c[:, 0, 0], 0.5 * (c[:, 0, 1] + c[:, 1, 0]), c[:, 1, 1]
    det = a * d - b * b
    q = d * e[:, 0] ** 2 - 2 * b * e[:, 0] * e[:, 1] + a * e[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(det > 0, q / det, np.where(np.hypot(e[:, 0], e[:, 1]) > 0, np.inf, 0.0))
    return out


def heading_nees(heading_err_rad: np.ndarray, var_heading_rad2: np.ndarray) -> np.ndarray:
    """Squared wrapped heading errors over their variances (inf where the variance is 0)."""
    e = np.asarray(heading_err_rad, float)
    v = np.asarray(var_heading_rad2, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(v > 0, e * e / v, np.where(e != 0, np.inf, 0.0))


def disagreement_m(traj: Trajectory, meas) -> np.ndarray:
    """(N,) metres: per frame of ``traj``, the median over the frames within
    :data:`DISAGREEMENT_HALF_WINDOW` of the distance from the tracked position to the
    nearest valid candidate of ``meas`` (the :class:`Measurements` it was tracked from)."""
    if len(meas) != len(traj) or tuple(meas.names) != tuple(traj.names):
        raise ValueError(f"trajectory {traj.source or '(unnamed)'} ({len(traj)} frames) and measurements "
                         f"{meas.source or '(unnamed)'} ({len(meas)} frames) are not of the same frames")
    if len(traj) == 0:
        return np.zeros(0)
    d = np.linalg.norm(np.asarray(meas.pos_m, float) - traj.pos_m[:, None, :], axis=2)
    d = np.where(np.asarray(meas.valid, bool), d, np.inf).min(axis=1)
    w = DISAGREEMENT_HALF_WINDOW
    if w == 0:
        return d
    # the running median, the end frames repeated (numpy's windows: scipy.ndimage costs 0.5 s of import)
    padded = np.concatenate([np.full(w, d[0]), d, np.full(w, d[-1])])
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * w + 1), axis=1)


@dataclass(frozen=True)
class FrameNEES:
    """Per-frame NEES of one trajectory against its ground truth."""

    position: np.ndarray   # (N,) chi2(2) when the covariance is right
    heading: np.ndarray    # (N,) chi2(1) when sigma_heading_rad is right

    @classmethod
    def of(cls, traj: Trajectory, truth_pos_m, truth_heading_rad) -> "FrameNEES":
        p, h = _check_truth(traj, truth_pos_m, truth_heading_rad)
        return cls(position_nees(traj.pos_m - p, traj.cov[:, :2, :2]),
                   heading_nees(angle_diff_rad(traj.heading_rad, h), traj.cov[:, 2, 2]))

    @classmethod
    def concat(cls, items: list["FrameNEES"]) -> "FrameNEES":
        return cls(np.concatenate([x.position for x in items]), np.concatenate([x.heading for x in items]))


# scipy.stats.chi2.ppf(level, dof) of the levels above, as scipy computes them (the test
# checks every one bit for bit): importing scipy.stats costs a second of every `run`
_CHI2_PPF = {
    (0.1, 1): 0.01579077409343122, (0.2, 1): 0.0641847546673016, (0.3, 1): 0.14847186183254538,
    (0.4, 1): 0.2749958977284559, (0.5, 1): 0.454936423119572, (0.6, 1): 0.7083263008007934,
    (0.68, 1): 0.988946481478023, (0.7, 1): 1.0741941708575846, (0.8, 1): 1.642374415149818,
    (0.9, 1): 2.705543454095404, (0.95, 1): 3.841458820694124, (0.99, 1): 6.6348966010212145,
    (0.1, 2): 0.21072103131565273, (0.2, 2): 0.4462871026284195, (0.3, 2): 0.7133498878774648,
    (0.4, 2): 1.0216512475319817, (0.5, 2): 1.386294361119891, (0.6, 2): 1.83258146374831,
    (0.68, 2): 2.27886856637673, (0.7, 2): 2.407945608651872, (0.8, 2): 3.218875824868201,
    (0.9, 2): 4.605170185988092, (0.95, 2): 5.991464547107979, (0.99, 2): 9.21034037197618,
}


def chi2_ppf(level: float, dof: int) -> float:
    """``scipy.stats.chi2.ppf(level, dof)`` (the levels of this module without importing scipy.stats)."""
    v = _CHI2_PPF.get((float(level), int(dof)))
    if v is not None:
        return v
    from scipy.stats import chi2
    return float(chi2.ppf(level, dof))


def coverage(nees: np.ndarray, level: float, dof: int) -> float:
    """Share of frames whose NEES lies inside the ``level`` region of chi2(``dof``)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"coverage level must lie in (0, 1), got {level}")
    x = np.asarray(nees, float)
    if len(x) == 0:
        raise ValueError("coverage of no frames")
    return float(np.mean(x <= chi2_ppf(level, dof)))


@dataclass(frozen=True)
class CoverageStats:
    """How well a trajectory's covariance describes its errors (see the module doc).

    ``pos_cover_68`` / ``pos_cover_95``: share of frames whose true position lies in
    the 68 % / 95 % ellipse (nominal 0.68 / 0.95); ``pos_nees_mean`` (nominal 2) and
    ``pos_nees_median`` (nominal 1.386); the same for the heading interval
    (``heading_*``: nominal mean 1, median 0.455)."""

    frames: int
    pos_cover_68: float
    pos_cover_95: float
    pos_nees_mean: float
    pos_nees_median: float
    heading_cover_68: float
    heading_cover_95: float
    heading_nees_mean: float
    heading_nees_median: float

    @classmethod
    def from_nees(cls, nees: FrameNEES) -> "CoverageStats":
        p, h = nees.position, nees.heading
        return cls(int(len(p)), coverage(p, 0.68, 2), coverage(p, 0.95, 2), float(np.mean(p)), float(np.median(p)),
                   coverage(h, 0.68, 1), coverage(h, 0.95, 1), float(np.mean(h)), float(np.median(h)))

    @classmethod
    def of(cls, traj: Trajectory, truth_pos_m, truth_heading_rad) -> "CoverageStats":
        return cls.from_nees(FrameNEES.of(traj, truth_pos_m, truth_heading_rad))

    def summary(self) -> str:
        """One line for the console."""
        return (f"95 % ellipse covers {100 * self.pos_cover_95:.1f} %, 68 % {100 * self.pos_cover_68:.1f} % "
                f"(pos NEES mean {self.pos_nees_mean:.2f}, median {self.pos_nees_median:.2f}; nominal 2, 1.39) | "
                f"heading 95 % {100 * self.heading_cover_95:.1f} %, 68 % {100 * self.heading_cover_68:.1f} % "
                f"(NEES mean {self.heading_nees_mean:.2f}; nominal 1)")


def reliability(nees: FrameNEES, levels=RELIABILITY_LEVELS) -> dict[str, list[tuple[float, float]]]:
    """(expected, observed) coverage at every level, for ``position`` and ``heading``."""
    return {"position": [(float(a), coverage(nees.position, a, 2)) for a in levels],
            "heading": [(float(a), coverage(nees.heading, a, 1)) for a in levels]}


# --- calibrating ----------------------------------------------------------------------

@dataclass(frozen=True)
class CovarianceCalibration:
    """The post-step on a tracker's covariance (see the module doc). The identity
    (scale 1, floor 0) leaves a trajectory as it is."""

    pos_scale: float = 1.0
    pos_floor_m: float = 0.0
    heading_scale: float = 1.0
    heading_floor_rad: float = 0.0
    # position scale by disagreement bin (see :func:`disagreement_m`): ``pos_bin_scales[j]``
    # for the frames with edges[j-1] < disagreement <= edges[j] (open at the ends), on top of
    # ``pos_scale``; empty: the one ``pos_scale`` for every frame
    pos_bin_edges_m: tuple = ()
    pos_bin_scales: tuple = ()
    info: dict = field(default_factory=dict, compare=False)
    # the reference frames it was fitted on (an ErrorSample; None when read from the disk cache)
    sample: object | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        for nm in ("pos_scale", "heading_scale"):
            v = getattr(self, nm)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"CovarianceCalibration.{nm} must be finite and > 0, got {v}")
        for nm in ("pos_floor_m", "heading_floor_rad"):
            v = getattr(self, nm)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"CovarianceCalibration.{nm} must be finite and >= 0, got {v}")
        edges = tuple(float(x) for x in self.pos_bin_edges_m)
        scales = tuple(float(x) for x in self.pos_bin_scales)
        object.__setattr__(self, "pos_bin_edges_m", edges)
        object.__setattr__(self, "pos_bin_scales", scales)
        if scales and len(scales) != len(edges) + 1:
            raise ValueError(f"CovarianceCalibration: {len(scales)} bin scales for {len(edges)} bin edges "
                             f"(expected {len(edges) + 1})")
        if edges and not scales:
            raise ValueError("CovarianceCalibration: bin edges without bin scales")
        if not all(np.isfinite(e) and e >= 0 for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
            raise ValueError(f"CovarianceCalibration.pos_bin_edges_m must be finite, >= 0 and increasing, got {edges}")
        if not all(np.isfinite(x) and x > 0 for x in scales):
            raise ValueError(f"CovarianceCalibration.pos_bin_scales must be finite and > 0, got {scales}")

    @property
    def is_identity(self) -> bool:
        return self.pos_scale == 1.0 and self.heading_scale == 1.0 and self.pos_floor_m == 0 \
            and self.heading_floor_rad == 0 and not self.pos_bin_scales

    @property
    def binned(self) -> bool:
        """True when the position scale depends on the frame's disagreement (needs the measurements)."""
        return bool(self.pos_bin_scales)

    def pos_scales(self, disagreement: np.ndarray | None, n: int) -> np.ndarray:
        """(n,) the position scale of every frame."""
        if not self.binned:
            return np.full(n, self.pos_scale)
        if disagreement is None:
            raise ValueError("this covariance calibration scales the position by the track's disagreement "
                             "with its measurements: pass them")
        f = np.asarray(disagreement, float)
        if f.shape != (n,):
            raise ValueError(f"disagreement has shape {f.shape}, expected ({n},)")
        return self.pos_scale * np.asarray(self.pos_bin_scales)[np.searchsorted(self.pos_bin_edges_m, f, "left")]

    def apply_cov(self, cov: np.ndarray, disagreement: np.ndarray | None = None) -> np.ndarray:
        """(N, 3, 3) -> (N, 3, 3): D cov D + diag(floor^2) with D = diag(sqrt scales), the
        position scale of each frame from its ``disagreement`` (m) when :attr:`binned`."""
        c = np.asarray(cov, float)
        if c.ndim != 3 or c.shape[1:] != (3, 3):
            raise ValueError(f"covariance has shape {c.shape}, expected (N, 3, 3)")
        sp = np.sqrt(self.pos_scales(disagreement, len(c)))
        d = np.stack([sp, sp, np.full(len(c), np.sqrt(self.heading_scale))], axis=1)
        out = c * d[:, :, None] * d[:, None, :]
        out = out + np.diag([self.pos_floor_m ** 2, self.pos_floor_m ** 2, self.heading_floor_rad ** 2])[None]
        return out

    def apply(self, traj: Trajectory, meas=None) -> Trajectory:
        """The trajectory with its covariance calibrated (unchanged without one); ``meas``:
        the measurements it was tracked from (needed when :attr:`binned`)."""
        if traj.cov is None:
            return traj
        f = disagreement_m(traj, meas) if self.binned and meas is not None else None
        return replace(traj, cov=self.apply_cov(traj.cov, f),
                       extra={**traj.extra, "covariance_calibration": self.params()})

    def params(self) -> dict:
        return {"pos_scale": self.pos_scale, "pos_floor_m": self.pos_floor_m, "heading_scale": self.heading_scale,
                "heading_floor_rad": self.heading_floor_rad, "pos_bin_edges_m": list(self.pos_bin_edges_m),
                "pos_bin_scales": list(self.pos_bin_scales)}

    def pos_scale_text(self) -> str:
        if not self.binned:
            return f"x{self.pos_scale:.2f}"
        s = [self.pos_scale * x for x in self.pos_bin_scales]
        return ("x" + "/".join(f"{x:.2f}" for x in s) + " by disagreement (bins at "
                + ", ".join(f"{e:.2f}" for e in self.pos_bin_edges_m) + " m)")

    def summary(self) -> str:
        why = self.info.get("reason")
        if why:
            return f"not calibrated ({why})"
        fit = self.info.get("fit_coverage", {})
        if "validation_video" in self.info:
            runs = (f"the validation video {self.info['validation_video']} (the validation model's measurements, "
                    "tracked against the training videos only; its")
        else:
            runs = (f"{self.info.get('runs', 0)} reference runs (each tracked with a tracker calibrated on the other "
                    "reference videos only; their")
        return (f"position {self.pos_scale_text()} + ({self.pos_floor_m:.3f} m)^2, heading x{self.heading_scale:.2f} "
                f"+ ({np.degrees(self.heading_floor_rad):.2f} deg)^2; fitted on {self.info.get('frames', 0)} frames "
                f"of {runs} 95 %/68 % position coverage {_pct(fit.get('pos_cover_95'))}/"
                f"{_pct(fit.get('pos_cover_68'))} before {_pct(fit.get('raw_pos_cover_95'))}/"
                f"{_pct(fit.get('raw_pos_cover_68'))})")


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def _grid_fit(nees_fn, scales, floors, dof: int, levels) -> tuple[float, float, float]:
    """The (scale, floor) of the grid whose coverage is closest to ``levels`` (sum of
    squares), the least inflation among near ties. ``nees_fn(scales, floor)`` gives the
    (len(scales), N) NEES of every frame under every scale with that floor."""
    lv = np.asarray(levels, float)
    thr = np.array([chi2_ppf(a, dof) for a in lv])
    a = np.asarray(scales, float)
    best = None
    for b in floors:
        x = nees_fn(a, b)                                          # (A, N)
        cov = np.stack([np.mean(x <= t, axis=1) for t in thr], 1)  # (A, L)
        loss = np.sum((cov - lv[None]) ** 2, axis=1) + 1e-6 * (np.abs(np.log(a)) + b)
        j = int(np.argmin(loss))
        if best is None or loss[j] < best[0]:
            best = (float(loss[j]), float(a[j]), float(b))
    return best[1], best[2], best[0]


def _pos_nees_grid(pos_err_m: np.ndarray, cov_pos: np.ndarray):
    """``nees_fn`` of :func:`_grid_fit` for positions: in each frame's eigenbasis,
    e^T (a C + b^2 I)^-1 e = sum_j e_j^2 / (a lambda_j + b^2)."""
    c = 0.5 * (cov_pos + np.swapaxes(cov_pos, 1, 2))
    lam, vec = np.linalg.eigh(c)
    lam = np.maximum(lam, 0.0)
    ej2 = np.einsum("nij,ni->nj", vec, pos_err_m) ** 2

    def f(a, b):
        with np.errstate(divide="ignore", invalid="ignore"):
            d = a[:, None, None] * lam[None] + b * b
            q = np.where(ej2[None] > 0, ej2[None] / d, 0.0)
        return q.sum(axis=2)
    return f


def _heading_nees_grid(err_rad: np.ndarray, var: np.ndarray):
    e2 = err_rad * err_rad

    def f(a, b):
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(e2[None] > 0, e2[None] / (a[:, None] * var[None] + b * b), 0.0)
    return f


@dataclass(frozen=True)
class ErrorSample:
    """What a covariance fit needs of reference runs, pooled: per frame the position
    error (N, 2) and its 2x2 covariance, the wrapped heading error and its variance."""

    pos_err_m: np.ndarray
    cov_pos: np.ndarray
    heading_err_rad: np.ndarray
    var_heading: np.ndarray
    run: np.ndarray | None = None   # (N,) int: which reference run (video) each frame is of; None: one run
    disagreement_m: np.ndarray | None = None   # (N,) :func:`disagreement_m` of each frame; None: not known

    @classmethod
    def of(cls, runs: list[tuple]) -> "ErrorSample":
        """From ``(trajectory, labelled video)`` or ``(trajectory, labelled video,
        measurements)`` runs (with the measurements of every run: the disagreement too)."""
        pe, cp, he, vh, ri, dg = [], [], [], [], [], []
        for i, (traj, video, *meas) in enumerate(runs):
            p, h = _check_truth(traj, video.pos_m, video.heading_rad)
            pe.append(traj.pos_m - p)
            cp.append(traj.cov[:, :2, :2])
            he.append(angle_diff_rad(traj.heading_rad, h))
            vh.append(traj.cov[:, 2, 2])
            ri.append(np.full(len(traj), i))
            dg.append(disagreement_m(traj, meas[0]) if meas and meas[0] is not None else None)
        if not pe:
            return cls(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros(0), np.zeros(0, int))
        return cls(np.concatenate(pe), np.concatenate(cp), np.concatenate(he), np.concatenate(vh), np.concatenate(ri),
                   None if any(d is None for d in dg) else np.concatenate(dg))

    def offsets(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per run the median position error (R, 2) and median heading error (R,): the
        constant part of a video's errors (its labels' own offset, a biased data
        association); None with fewer than two runs."""
        if self.run is None or len(np.unique(self.run)) < 2:
            return None
        ids = np.unique(self.run)
        return (np.array([np.median(self.pos_err_m[self.run == i], axis=0) for i in ids]),
                np.array([np.median(self.heading_err_rad[self.run == i]) for i in ids]))

    def __len__(self) -> int:
        return len(self.pos_err_m)

    def strided(self, n_max: int) -> "ErrorSample":
        if len(self) <= n_max:
            return self
        i = np.linspace(0, len(self) - 1, n_max).round().astype(int)
        return self.subset(i)

    def subset(self, i) -> "ErrorSample":
        """The frames ``i`` (indices or a boolean mask)."""
        return ErrorSample(self.pos_err_m[i], self.cov_pos[i], self.heading_err_rad[i], self.var_heading[i],
                           None if self.run is None else self.run[i],
                           None if self.disagreement_m is None else self.disagreement_m[i])


def _fit_pos_bins(s: ErrorSample, n_bins: int, floor_m: float, levels):
    """``(edges, scales, loss)`` of a position scale per disagreement bin (edges at the
    quantiles of ``s``'s finite disagreements), or None when a bin would hold fewer than
    :data:`MIN_FIT_FRAMES` frames."""
    f = s.disagreement_m
    fin = f[np.isfinite(f)]
    if n_bins > 1 and len(fin) == 0:
        return None
    edges = np.unique(np.quantile(fin, np.arange(1, n_bins) / n_bins)) if n_bins > 1 else np.zeros(0)
    if len(edges) != n_bins - 1:
        return None
    b = np.searchsorted(edges, f, "left")
    scales, loss = [], 0.0
    for j in range(n_bins):
        m = b == j
        if m.sum() < MIN_FIT_FRAMES:
            return None
        a, _, lj = _grid_fit(_pos_nees_grid(s.pos_err_m[m], s.cov_pos[m]), POS_SCALE_GRID, (floor_m,), 2, levels)
        scales.append(a)
        loss += lj * m.mean()
    return tuple(float(e) for e in edges), tuple(scales), float(loss)


def _coverage_loss(nees: np.ndarray, dof: int, levels) -> float:
    return float(sum((coverage(nees, lv, dof) - lv) ** 2 for lv in levels))


def _choose_pos_bins(s: ErrorSample, floor_m: float, levels) -> tuple[int, dict]:
    """The number of disagreement bins (1..:data:`MAX_POS_BINS`) whose fit on all runs but
    one best matches ``levels`` on the run left out, summed over the runs (fewer bins on a tie)."""
    eye = np.eye(2)[None]
    losses: dict[int, float] = {}
    for nb in range(1, MAX_POS_BINS + 1):
        total = 0.0
        for r in np.unique(s.run):
            fit = _fit_pos_bins(s.subset(s.run != r), nb, floor_m, levels)
            if fit is None:
                total = np.inf
                break
            edges, scales, _ = fit
            test = s.subset(s.run == r)
            k = np.asarray(scales)[np.searchsorted(edges, test.disagreement_m, "left")]
            total += _coverage_loss(position_nees(test.pos_err_m, k[:, None, None] * test.cov_pos
                                                  + floor_m ** 2 * eye), 2, levels)
        losses[nb] = float(total)
    best = min(losses, key=lambda nb: (losses[nb], nb))
    return best, losses


def fit_from_errors(sample: ErrorSample, levels=FIT_LEVELS) -> CovarianceCalibration:
    """The calibration whose coverage on ``sample`` is closest to ``levels`` (see the module doc).

    With two or more runs the floors are the root mean square of the runs' offsets
    (:meth:`ErrorSample.offsets`: per axis for the position) and only the scales are
    fitted; with one run the floors are fitted too."""
    if len(sample) < MIN_FIT_FRAMES:
        return CovarianceCalibration(info={"reason": f"too few reference frames ({len(sample)} < {MIN_FIT_FRAMES})",
                                           "frames": len(sample)})
    s = sample.strided(MAX_FIT_FRAMES)
    eye = np.eye(2)[None]
    off = sample.offsets()
    if off is None:
        pos_floors, heading_floors = POS_FLOOR_GRID_M, HEADING_FLOOR_GRID_RAD
    else:
        pos_floors = (float(np.sqrt(np.mean(np.sum(off[0] ** 2, axis=1)) / 2)),)
        heading_floors = (float(np.sqrt(np.mean(off[1] ** 2))),)
    pa, pb, ploss = _grid_fit(_pos_nees_grid(s.pos_err_m, s.cov_pos), POS_SCALE_GRID, pos_floors, 2, levels)
    ha, hb, hloss = _grid_fit(_heading_nees_grid(s.heading_err_rad, s.var_heading), HEADING_SCALE_GRID,
                              heading_floors, 1, levels)
    bins_info: dict = {}
    cal = CovarianceCalibration(pa, pb, ha, hb)
    if off is not None and s.disagreement_m is not None:
        n_bins, inner = _choose_pos_bins(s, pb, levels)
        bins_info = {"pos_bins": n_bins, "pos_bins_inner_loss": {str(k): v for k, v in inner.items()}}
        if n_bins > 1:
            edges, scales, ploss = _fit_pos_bins(s, n_bins, pb, levels)
            cal = CovarianceCalibration(1.0, pb, ha, hb, edges, scales)
    raw = FrameNEES(position_nees(sample.pos_err_m, sample.cov_pos), heading_nees(sample.heading_err_rad,
                                                                                  sample.var_heading))
    k = cal.pos_scales(sample.disagreement_m if cal.binned else None, len(sample))
    after = FrameNEES(position_nees(sample.pos_err_m, k[:, None, None] * sample.cov_pos + pb * pb * eye),
                      heading_nees(sample.heading_err_rad, ha * sample.var_heading + hb * hb))
    ca, cr = CoverageStats.from_nees(after), CoverageStats.from_nees(raw)
    fit_cov = {**{k: v for k, v in asdict(ca).items() if "cover" in k},
               **{f"raw_{k}": v for k, v in asdict(cr).items() if "cover" in k}}
    at_edge = [nm for nm, v, grid in (("pos_scale", pa, POS_SCALE_GRID), ("pos_floor_m", pb, pos_floors),
                                      ("heading_scale", ha, HEADING_SCALE_GRID),
                                      ("heading_floor_rad", hb, heading_floors))
               if len(grid) > 1 and (v == grid[-1] or (v == grid[0] and "scale" in nm))]
    at_edge += [f"pos_bin_scale[{j}]" for j, v in enumerate(cal.pos_bin_scales)
                if v in (POS_SCALE_GRID[0], POS_SCALE_GRID[-1])]
    if at_edge:
        log.warning("covariance calibration: %s at the edge of the grid", ", ".join(at_edge))
    return replace(cal, info={"frames": len(sample), "levels": list(levels), "loss_pos": ploss, "loss_heading": hloss,
                              "fit_coverage": fit_cov, "at_grid_edge": at_edge,
                              "floors": "fitted" if off is None else "run offsets", **bins_info}, sample=sample)


def fit_from_runs(runs: list[tuple], levels=FIT_LEVELS) -> CovarianceCalibration:
    """:func:`fit_from_errors` on (trajectory, labelled video[, measurements]) runs pooled."""
    cal = fit_from_errors(ErrorSample.of(runs), levels)
    return replace(cal, info={**cal.info, "runs": len(runs)})


# --- the fit from a store context -----------------------------------------------------

_CACHE: "OrderedDict[str, CovarianceCalibration]" = OrderedDict()
_CACHE_SIZE = 64
SOURCES = ("trackers/*.py", "measurement.py", "odometry.py", "config.py", "angles.py", "uncertainty.py")


def _source_hash() -> str:
    """Digest of the sources a fit depends on (the trackers' code, :data:`SOURCES`)."""
    root = Path(__file__).resolve().parent
    return code_digest(*sorted(q for pat in SOURCES for q in root.glob(pat)))


def _context_key(tracker: str, context, levels) -> str:
    h = hashlib.sha1()
    cfg = context.config_path
    h.update(repr((VERSION, tracker, int(context.seed), tuple(levels), _source_hash(),
                   None if cfg is None else Path(cfg).read_bytes())).encode())
    for meas, video in context.calibration:
        arrays = [meas.pos_m, meas.heading_rad, meas.score, meas.valid, meas.cov, meas.t_s, video.pos_m,
                  video.heading_rad]
        if meas.evidence is not None:
            arrays += [meas.evidence.inliers, meas.evidence.verified, meas.evidence.refined,
                       meas.evidence.refined_cov]
        o = meas.odometry
        if o is not None:
            arrays += [o.dtheta_rad, o.sigma_theta_rad, o.dpos_m, o.sigma_xy_m, o.dir_rad, o.sigma_dir_rad]
        h.update(b"O" if o is not None else b"-")
        for a in arrays:
            if a is not None:
                h.update(np.ascontiguousarray(a).tobytes())
        h.update(b"|")
    return h.hexdigest()[:24]


def reference_runs(tracker: str, context) -> list[tuple[Trajectory, object, object]]:
    """Each calibration pair tracked by ``tracker`` built from a context that holds the
    *other* pairs only (calibration and map): the reference runs a fit uses, as
    ``(trajectory, labelled video, the measurements it was tracked from)``."""
    from .trackers import make_tracker
    pairs = list(context.calibration)
    runs = []
    for i, (meas, video) in enumerate(pairs):
        others = [p for j, p in enumerate(pairs) if j != i]
        if not others:
            continue
        sub = replace(context, ref_pos_m=np.concatenate([v.pos_m for _, v in others]),
                      ref_heading_rad=np.concatenate([v.heading_rad for _, v in others]), calibration=others)
        traj = make_tracker(tracker, sub).track(meas)
        if traj.cov is not None and video.labelled:
            runs.append((traj, video, meas))
    return runs


def fit_covariance_calibration(tracker: str, context, cache_dir: Path | None = None,
                               levels=FIT_LEVELS) -> CovarianceCalibration:
    """The :class:`CovarianceCalibration` of ``tracker`` in the store of ``context``,
    fitted on :func:`reference_runs` (never on a query); the identity with the reason in
    ``info`` when there is nothing to fit on (fewer than two calibration pairs, a tracker
    without covariance). Cached in memory and under ``cache_dir/covariance/`` by its inputs."""
    if context is None or len(context.calibration) < 2:
        return CovarianceCalibration(info={"reason": "fewer than two calibration pairs (reference videos)"})

    def fit():
        runs = reference_runs(tracker, context)
        if not runs:
            return CovarianceCalibration(info={"reason": f"tracker {tracker} gives no covariance on the reference runs"})
        return fit_from_runs(runs, levels)

    return _cached(_context_key(tracker, context, levels), cache_dir, f"{tracker}-", fit,
                   {"tracker": tracker, "pairs": len(context.calibration)}, f"covariance calibration of {tracker}")


def _cached(key: str, cache_dir: Path | None, prefix: str, fit, info: dict, what: str) -> CovarianceCalibration:
    """The fit of ``key``: from memory, else from ``cache_dir/covariance/<prefix><key>.json``,
    else ``fit()`` with ``info`` added (then written there atomically)."""
    name = f"{prefix}{key}"
    if name in _CACHE:
        _CACHE.move_to_end(name)
        return _CACHE[name]
    path = Path(cache_dir) / "covariance" / f"{name}.json" if cache_dir is not None else None
    cal = _read(path) if path is not None else None
    if cal is None:
        cal = fit()
        cal = replace(cal, info={**cal.info, **info})
        if path is not None:
            from .cache import atomic_write_text
            atomic_write_text(path, json.dumps({"params": cal.params(), "info": cal.info}, default=float, indent=1))
    log.info("%s: %s", what, cal.summary())
    _CACHE[name] = cal
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return cal


def fit_validation_calibration(tracker: str, context, run, cache_dir: Path | None = None, odometry=None,
                               levels=FIT_LEVELS) -> CovarianceCalibration:
    """For a regressor, which has no calibration pairs (each would retrain it): the
    calibration fitted on one run, its validation video tracked from the validation
    model's measurements against the training videos' poses, as a query is against the
    reference set. ``run`` = ``(measurements, validation video, training videos)``
    (``validation_run()`` of :mod:`carttrack.localizers.posenet` / ``svr``);
    ``odometry``: a :class:`carttrack.geometry.odometry.VisualOdometry` to give the run its
    visual odometry against the training videos (as the query's). One run: the floors are
    fitted with the scales (:func:`fit_from_errors`). Cached like
    :func:`fit_covariance_calibration`, by the run's inputs."""
    from .trackers import make_tracker
    meas, video, train = run
    if not video.labelled or not train:
        return CovarianceCalibration(info={"reason": "no labelled validation video"})
    if odometry is not None:
        meas = replace(meas, odometry=odometry.estimate(video, train))
    sub = replace(context, ref_pos_m=np.concatenate([v.pos_m for v in train]),
                  ref_heading_rad=np.concatenate([v.heading_rad for v in train]), calibration=[])

    def fit():
        traj = make_tracker(tracker, sub).track(meas)
        if traj.cov is None:
            return CovarianceCalibration(info={"reason": f"tracker {tracker} gives no covariance"})
        return fit_from_runs([(traj, video, meas)], levels)

    return _cached(_context_key(tracker, replace(context, calibration=[(meas, video)]), levels), cache_dir,
                   f"{tracker}-validation-", fit, {"tracker": tracker, "validation_video": int(video.video_id)},
                   f"covariance calibration of {tracker} on the validation video {video.video_id}")


def _read(path: Path) -> CovarianceCalibration | None:
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        p = dict(d["params"])
        bins = {k: tuple(float(x) for x in p.pop(k)) for k in ("pos_bin_edges_m", "pos_bin_scales")}
        return CovarianceCalibration(**{k: float(v) for k, v in p.items()}, **bins, info=dict(d["info"]))
    except (ValueError, KeyError, TypeError, OSError) as e:
        log.warning("%s: damaged covariance calibration (%s); refitting", path, e)
        return None


def calibrate_trajectory(tracker: str, context, traj: Trajectory, cache_dir: Path | None = None, meas=None,
                         validation=None, odometry=None):
    """``(raw, calibrated, calibration)`` of a tracker's output in the store of
    ``context``: ``raw`` is None (and ``calibrated`` is ``traj``) when there was nothing
    to calibrate (no covariance, no calibration pairs: ``calibration.info["reason"]``).
    ``meas``: the measurements ``traj`` was tracked from (for a calibration by disagreement).
    ``validation``: a regressor's ``validation_run`` (a function giving the run, or None),
    called only when the context has no calibration pairs (:func:`fit_validation_calibration`,
    with ``odometry``): this is the one place that picks between the two fits."""
    if traj.cov is None:
        return None, traj, CovarianceCalibration(info={"reason": f"tracker {tracker} gives no covariance"})
    run = validation() if validation is not None and (context is None or len(context.calibration) < 2) else None
    if run is not None:
        cal = fit_validation_calibration(tracker, context, run, cache_dir, odometry)
    else:
        cal = fit_covariance_calibration(tracker, context, cache_dir)
    if cal.info.get("reason"):
        return None, traj, cal
    return traj, cal.apply(traj, meas), cal


def calibration_line(cal: CovarianceCalibration | None) -> str:
    """The ``covariance calibration: ...`` line of ``run`` (None: switched off)."""
    if cal is None:
        return "covariance calibration: off (--no-calibrate-covariance): the tracker's own covariance"
    return "covariance calibration: " + cal.summary()
