"""Motion model of a pushed shopping cart.

State ``(x, y, heading, v)``: position (m), heading (rad) and a signed speed along the
heading (m/s; the reference trajectories move along the heading, median 6 degrees
off, and mostly at 0.5-0.8 m/s). Over a step of ``dt`` seconds (from ``t_s``; frames
are 1/3 s apart with gaps up to about a minute):

* the speed does a random walk (std ``speed_sigma * sqrt(dt)``) reflected into
  ``[-reverse_max, speed_max]``: it can stop, push on, or reverse slowly;
* the heading does a random walk (std ``heading_sigma * sqrt(dt)``) plus, with
  probability ``1 - exp(-spin_rate * dt)``, a turn on the spot (std ``spin_sigma``);
* the position moves ``v * min(dt, coherence_s)`` along the mean heading, plus a
  lateral drift (std ``lateral_sigma * min(dt, coherence_s)``) and per-frame label
  jitter (std ``jitter_sigma``);
* beyond ``coherence_s`` (a gap: usually a stop, sometimes a walk elsewhere) the
  speed is not extrapolated; the position diffuses isotropically with std
  ``gap_sigma * (dt - coherence_s)`` and the heading with ``gap_heading_sigma * (dt -
  coherence_s)``: process noise grows with the real time elapsed, up to a gap of
  ``max_gap_s`` (10 minutes by default): after that long the cart may be anywhere in
  the store, and a longer gap says nothing more (without the cap a gap of years gives
  variances no solver can factor).

The smoother and the UKF use Gaussian versions of the same model
(:func:`between_sigmas`, :func:`ukf_process_cov`).

Every tracker uses the model through one object, :class:`CartMotionModel`, whose input
per step is the odometry of that step (:class:`OdometryStep`, from
:class:`carttrack.odometry.Odometry`; ``None`` = no odometry, the blind model above,
exactly). Where a step has odometry:

* heading change: ``dtheta_rad`` with its ``sigma_theta_rad`` replaces the random walk
  and the turns on the spot;
* displacement: a metric ``dpos_m`` (forward, left in the earlier pose's frame, std
  ``sigma_xy_m``) replaces the speed and the lateral drift; the smoothers add the label
  jitter ``jitter_sigma`` to its std unless the sigma already holds it (a visual metric
  step, calibrated against the labelled steps: ``OdometryStep.xy_holds_jitter``); the
  filters always add it (measured: without it the particle filter, which starts the
  smoother, turned video 0's orientation 1.2 deg worse, and the UKF lost 0.02 m pooled;
  evaluation/results_odometry_scale.md); a direction ``dir_rad``
  alone (visual odometry where the floor is not seen: no scale) keeps the speed's length and turns the step into
  that direction (std ``sigma_dir_rad``);
* robustness (odometry fails: a wrong match, a moving crowd): a step whose heading
  change departs from the median of its neighbours' (``SPIKE_WINDOW`` steps on each
  side) by more than ``odometry_max_jerk_deg`` is taken for a failure by the smoothers,
  their sequence start and the UKF (:func:`odometry_spikes`, :func:`reject_spikes`,
  :meth:`CartMotionModel.steps`): its direction is dropped and its heading change becomes
  the neighbours' median, loosely (the particle filter on its own keeps the raw steps:
  its mixture proposal below already survives a wrong step, and a true sharp turn
  replaced by the median cost it heading on the synthetic store's corners; the particle
  filter that starts a smoother runs on the smoother's cleaned odometry):
  a cart's turn rate is continuous, the labelled reference steps jerk by more than 8
  degrees in at most 0.33 % of the steps of any EgoCart video, while 37-100 % of the
  visual-odometry steps that do are failures (more than 3 degrees off); the particle
  filter propagates ``odometry_outlier_prob`` of its particles with the blind model (a
  mixture proposal: the blind particles survive a wrong step, the weights decide);
  the smoothers add odometry as a separate robust factor
  (:meth:`CartMotionModel.odometry_between`, Cauchy kernel) next to the blind between
  factor, optionally left out where it disagrees with the estimate by more than
  ``odometry_gate_sigmas`` (:meth:`CartMotionModel.odometry_consistent`; off by
  default: where the estimate follows wrong candidates the gate dropped exactly the
  right odometry that would hold the heading, see evaluation/results_odometry_tracking.md);
  the UKF predicts with odometry and falls back to the blind prediction when no
  candidate passes its gate after the odometry prediction but one does after the blind one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..angles import wrap_rad
from ..config import MotionConfig
from ..odometry import Odometry


def _reflect(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``v`` reflected into [lo, hi] at its ends: ``lo + y`` or ``lo + 2 span - y`` for
    ``y = (v - lo) mod 2 span``. The modulo (numpy's float remainder, ~10x slower than a
    subtraction) is applied only where ``v - lo`` is outside [0, span]: elsewhere it is
    the identity (``fmod`` is exact), so the values are the same bit for bit."""
    span = hi - lo
    if span <= 0:
        return np.full_like(v, lo)
    y = v - lo
    bad = np.flatnonzero((y < 0.0) | (y > span))  # (NaN stays NaN either way)
    if len(bad):
        yb = np.mod(y[bad], 2 * span)
        y[bad] = np.where(yb > span, 2 * span - yb, yb)
    y += lo
    return y


def split_dt(dt: float, cfg: MotionConfig) -> tuple[float, float]:
    """(coherent part, gap part) of an elapsed time; the gap part is at most ``max_gap_s``."""
    dt = max(float(dt), 0.0)
    c = min(dt, cfg.coherence_s)
    return c, min(dt - c, cfg.max_gap_s)


def heading_var(dt: float, cfg: MotionConfig) -> float:
    """Variance of the heading change over dt (random walk + turns on the spot + gap)."""
    c, g = split_dt(dt, cfg)
    dt = c + g
    p_spin = 1.0 - math.exp(-cfg.spin_rate_per_s * dt)
    return (cfg.heading_sigma_rad_per_sqrt_s ** 2 * dt + p_spin * cfg.spin_sigma_rad ** 2
            + (cfg.gap_heading_sigma_rad_per_s * g) ** 2)


def pf_predict(states: np.ndarray, dt: float, cfg: MotionConfig, rng: np.random.Generator) -> None:
    """Propagate particles (P, 4) = (x, y, heading, v) over dt seconds, in place."""
    p = len(states)
    c, g = split_dt(dt, cfg)
    dt = c + g
    z = rng.standard_normal((p, 5))
    v = states[:, 3] + z[:, 0] * (cfg.speed_sigma_mps_per_sqrt_s * math.sqrt(dt))
    v = _reflect(v, -cfg.reverse_max_mps, cfg.speed_max_mps)
    hs = cfg.heading_sigma_rad_per_sqrt_s * math.sqrt(dt)
    dh = z[:, 1] * math.hypot(hs, cfg.gap_heading_sigma_rad_per_s * g)
    p_spin = 1.0 - math.exp(-cfg.spin_rate_per_s * dt)
    if p_spin > 0:
        spin = np.flatnonzero(rng.random(p) < p_spin)  # few: only they get the turn (+0 elsewhere)
        dh[spin] += z[spin, 4] * cfg.spin_sigma_rad
    h0 = states[:, 2]
    hm = 0.5 * dh
    hm += h0
    ch, sh = np.cos(hm), np.sin(hm)
    fwd = states[:, 3] + v
    fwd *= 0.5
    fwd *= c
    lat = z[:, 2] * (cfg.lateral_sigma_mps * c)
    iso = math.hypot(cfg.jitter_sigma_m, cfg.gap_sigma_mps * g)
    zz = rng.standard_normal(p)
    dx = fwd * ch
    dx -= lat * sh
    dx += iso * z[:, 3]
    dy = fwd * sh
    dy += lat * ch
    dy += iso * zz
    states[:, 0] += dx
    states[:, 1] += dy
    states[:, 2] = wrap_rad(h0 + dh)
    states[:, 3] = v


def between_sigmas(dt: float, cfg: MotionConfig, min_heading_sigma_rad: float = 0.0) -> np.ndarray:
    """Std of the relative pose (forward, lateral, heading) over dt for a zero-mean
    Pose2 between factor (no speed state: the forward step has std
    ``smoother_speed_sigma * min(dt, coherence_s)``), in the frame of the earlier pose."""
    c, g = split_dt(dt, cfg)
    gap = cfg.gap_sigma_mps * g
    fwd = math.sqrt(cfg.jitter_sigma_m ** 2 + (cfg.smoother_speed_sigma_mps * c) ** 2 + gap ** 2)
    lat = math.sqrt(cfg.jitter_sigma_m ** 2 + (cfg.lateral_sigma_mps * c) ** 2 + gap ** 2)
    hd = max(math.sqrt(heading_var(dt, cfg)), min_heading_sigma_rad)
    return np.array([fwd, lat, hd])


def reverse_penalty(poses: np.ndarray, t_s: np.ndarray, cfg: MotionConfig) -> float:
    """Extra negative log-likelihood of the backward steps of a trajectory (N, 3).

    The smoother's between factors are zero-mean Gaussians: symmetric in the forward
    step, so a cart "pushed backwards" for seconds costs as little as one pushed
    forwards. The cart's forward step is rather a split normal: std
    :func:`between_sigmas`'s forward std ahead, and behind ``reverse_max_mps / 2``
    per second (a backward push reaches the limit at two sigma) plus the jitter and
    gap terms. This returns the difference of the two, summed over steps:
    ``0.5 * fwd^2 * (1 / sigma_back^2 - 1 / sigma_fwd^2)`` for each ``fwd < 0``."""
    if len(poses) < 2:
        return 0.0
    d = np.diff(poses[:, :2], axis=0)
    h = poses[:-1, 2]
    fwd = np.cos(h) * d[:, 0] + np.sin(h) * d[:, 1]
    total = 0.0
    for f, dt in zip(fwd, np.diff(np.asarray(t_s, float))):
        if f >= 0.0:
            continue
        c, g = split_dt(dt, cfg)
        s_fwd = between_sigmas(dt, cfg)[0]
        s_back = math.sqrt(cfg.jitter_sigma_m ** 2 + (0.5 * cfg.reverse_max_mps * c) ** 2 + (cfg.gap_sigma_mps * g) ** 2)
        total += 0.5 * f * f * (1.0 / s_back ** 2 - 1.0 / s_fwd ** 2)
    return float(total)


def ukf_fx(x: np.ndarray, dt: float, cfg: MotionConfig) -> np.ndarray:
    """Mean motion of the UKF state (x, y, heading, v): move v * min(dt, coherence) along
    the heading, with v clipped to [-reverse_max, speed_max]."""
    c, _ = split_dt(dt, cfg)
    out = np.array(x, float)
    v = min(max(x[3], -cfg.reverse_max_mps), cfg.speed_max_mps)  # the cart's speed limits
    out[0] += v * c * math.cos(x[2])
    out[1] += v * c * math.sin(x[2])
    out[2] = wrap_rad(x[2])
    out[3] = v
    return out


def ukf_process_cov(dt: float, cfg: MotionConfig) -> np.ndarray:
    """Additive process noise Q (4, 4) of the UKF over dt (isotropic position noise)."""
    c, g = split_dt(dt, cfg)
    dt = c + g
    pos = cfg.jitter_sigma_m ** 2 + (cfg.lateral_sigma_mps * c) ** 2 + (cfg.gap_sigma_mps * g) ** 2
    v = cfg.speed_sigma_mps_per_sqrt_s ** 2 * dt
    if g > 0:  # after a gap the speed is unknown
        v += (0.5 * cfg.speed_max_mps) ** 2
    return np.diag([pos, pos, heading_var(dt, cfg), v])


# --- the motion model as one object, odometry as its input ---------------------------------------

# A standard deviation that carries no information in a Pose2 between factor (m): the
# translation of a rotation-only odometry factor, the length of a direction-only one.
UNINFORMATIVE_SIGMA_M = 100.0


@dataclass(frozen=True)
class OdometryStep:
    """What is known about one step i-1 -> i (see :class:`carttrack.odometry.Odometry`):
    NaN = unknown."""

    dtheta_rad: float = math.nan
    sigma_theta_rad: float = math.nan
    dpos_m: tuple[float, float] = (math.nan, math.nan)
    sigma_xy_m: float = math.nan
    dir_rad: float = math.nan
    sigma_dir_rad: float = math.nan
    xy_holds_jitter: bool = False  # sigma_xy_m already holds the labels' jitter (calibrated on labelled steps)

    @property
    def has_rotation(self) -> bool:
        return math.isfinite(self.dtheta_rad)

    @property
    def has_displacement(self) -> bool:
        return math.isfinite(self.dpos_m[0])

    @property
    def has_direction(self) -> bool:
        return math.isfinite(self.dir_rad) and not self.has_displacement

    @property
    def empty(self) -> bool:
        return not (self.has_rotation or self.has_displacement or math.isfinite(self.dir_rad))


SPIKE_WINDOW = 3  # steps on each side whose median heading change a step is compared with


def _neighbour_median(x: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Per step the median of the known values of the ``window`` steps on each side (the
    step itself left out) and whether there are at least two of them."""
    n = len(x)
    pad = np.r_[np.full(window, np.nan), x, np.full(window, np.nan)]
    idx = np.arange(n)[:, None] + np.r_[np.arange(window), np.arange(window + 1, 2 * window + 1)][None, :]
    nb = pad[idx]  # (N, 2 window)
    enough = np.isfinite(nb).sum(axis=1) >= 2
    return np.nanmedian(np.where(enough[:, None], nb, 0.0), axis=1), enough  # rows without enough: 0, unused


def odometry_spikes(dtheta_rad: np.ndarray, max_jerk_rad: float, window: int = SPIKE_WINDOW) -> np.ndarray:
    """(N,) bool: the steps whose heading change differs from the median of the known
    changes of the ``window`` steps on each side (at least two of them) by more than
    ``max_jerk_rad``; NaN (unknown) steps are never spikes. ``max_jerk_rad <= 0``: none."""
    x = np.asarray(dtheta_rad, float)
    n = len(x)
    if max_jerk_rad <= 0 or n < 3:
        return np.zeros(n, bool)
    med, enough = _neighbour_median(x, window)
    return enough & np.isfinite(x) & (np.abs(wrap_rad(np.where(np.isfinite(x), x, 0.0) - med)) > max_jerk_rad)


def reject_spikes(odometry: Odometry | None, max_jerk_rad: float) -> Odometry | None:
    """``odometry`` with the measurements of the steps of :func:`odometry_spikes` rejected:
    one failed essential matrix gives a wrong rotation and direction, so the direction
    (and any displacement) is dropped, and the heading change becomes what the cart's
    continuous turn rate says, the median of the neighbours' (:func:`odometry_spikes`),
    with the std ``max_jerk_rad / 3`` (a true jerk beyond the threshold is a 3-sigma
    event): tighter than the blind model's random walk and spins, which would let the
    heading go wherever the candidates say. The same object when there are none."""
    if odometry is None:
        return None
    bad = odometry_spikes(odometry.dtheta_rad, max_jerk_rad)
    if not bad.any():
        return odometry
    med, _ = _neighbour_median(odometry.dtheta_rad, SPIKE_WINDOW)
    keep = np.where(bad, np.nan, 1.0)
    return replace(odometry, dtheta_rad=np.where(bad, med, odometry.dtheta_rad),
                   sigma_theta_rad=np.where(bad, max_jerk_rad / 3.0, odometry.sigma_theta_rad),
                   dpos_m=odometry.dpos_m * keep[:, None], sigma_xy_m=odometry.sigma_xy_m * keep,
                   dir_rad=odometry.dir_rad * keep, sigma_dir_rad=odometry.sigma_dir_rad * keep)


def odometry_steps(odometry: Odometry | None, n: int) -> list[OdometryStep | None]:
    """Per frame the step into it (``None`` where nothing is known, and for frame 0)."""
    if odometry is None:
        return [None] * n
    odometry.check(n)
    out: list[OdometryStep | None] = [None] * n
    for i in range(1, n):
        s = OdometryStep(float(odometry.dtheta_rad[i]), float(odometry.sigma_theta_rad[i]),
                         (float(odometry.dpos_m[i, 0]), float(odometry.dpos_m[i, 1])), float(odometry.sigma_xy_m[i]),
                         float(odometry.dir_rad[i]), float(odometry.sigma_dir_rad[i]),
                         odometry.xy_sigma_holds_jitter)
        out[i] = None if s.empty else s
    return out


class CartMotionModel:
    """The cart's motion model (module doc) for every tracker: particle propagation,
    the smoother's between factors, the UKF's mean motion and process noise, each with
    an optional odometry step as input (``None``: the blind model, bit for bit)."""

    def __init__(self, cfg: MotionConfig, min_heading_sigma_rad: float = 0.0):
        self.cfg = cfg
        self.min_heading_sigma_rad = float(min_heading_sigma_rad)

    # --- shared pieces ---
    def clean(self, odometry: Odometry | None) -> Odometry | None:
        """The odometry the smoothers and the UKF use: its spikes (:func:`odometry_spikes`,
        beyond ``odometry_max_jerk_deg``) rejected (:func:`reject_spikes`)."""
        return reject_spikes(odometry, math.radians(self.cfg.odometry_max_jerk_deg))

    def steps(self, odometry: Odometry | None, n: int) -> list[OdometryStep | None]:
        """Per frame the step into it (:func:`odometry_steps`) of the cleaned odometry."""
        return odometry_steps(self.clean(odometry), n)

    def split_dt(self, dt: float) -> tuple[float, float]:
        return split_dt(dt, self.cfg)

    def heading_var(self, dt: float) -> float:
        return heading_var(dt, self.cfg)

    def reverse_penalty(self, poses: np.ndarray, t_s: np.ndarray) -> float:
        return reverse_penalty(poses, t_s, self.cfg)

    # --- particle filter ---
    def propagate(self, states: np.ndarray, dt: float, rng: np.random.Generator,
                  step: OdometryStep | None = None) -> None:
        """Propagate particles (P, 4) = (x, y, heading, v) over dt, in place. With an
        odometry step, all but ``odometry_outlier_prob`` of the particles (drawn anew
        each step) move by the odometry; the rest by the blind model."""
        if step is None or step.empty:
            pf_predict(states, dt, self.cfg, rng)
            return
        cfg = self.cfg
        h0 = states[:, 2].copy()
        x0 = states[:, :2].copy()
        v0 = states[:, 3].copy()
        pf_predict(states, dt, cfg, rng)  # blind proposal for every particle (and the new speed)
        p = len(states)
        use = rng.random(p) >= cfg.odometry_outlier_prob
        m = int(use.sum())
        if m == 0:
            return
        c, g = split_dt(dt, cfg)
        z = rng.standard_normal((m, 4))
        h0u = h0[use]
        if step.has_rotation:
            h1 = h0u + step.dtheta_rad + z[:, 0] * step.sigma_theta_rad
        else:
            h1 = states[use, 2]  # wrapped blind heading; unwrapped below
            h1 = h0u + wrap_rad(h1 - h0u)
        iso = math.hypot(cfg.jitter_sigma_m, cfg.gap_sigma_mps * g)
        ch, sh = np.cos(h0u), np.sin(h0u)
        if step.has_displacement:
            f = step.dpos_m[0] + z[:, 1] * step.sigma_xy_m
            lt = step.dpos_m[1] + z[:, 2] * step.sigma_xy_m
            v = np.clip(f / c if c > 0 else states[use, 3], -cfg.reverse_max_mps, cfg.speed_max_mps)
        else:
            v = states[use, 3]
            length = np.abs(0.5 * (v0[use] + v) * c)
            if step.has_direction:
                d = step.dir_rad + z[:, 1] * step.sigma_dir_rad
                f, lt = length * np.cos(d), length * np.sin(d)
                v = np.where(math.cos(step.dir_rad) < 0, -np.abs(v), np.abs(v))
                v = np.clip(v, -cfg.reverse_max_mps, cfg.speed_max_mps)
            else:  # rotation only: the blind step's length along the mean heading, its lateral drift
                fwd = 0.5 * (v0[use] + v) * c
                hm = 0.5 * (h1 - h0u)
                lat = z[:, 2] * (cfg.lateral_sigma_mps * c)
                f = fwd * np.cos(hm) - lat * np.sin(hm)
                lt = fwd * np.sin(hm) + lat * np.cos(hm)
        xy = x0[use]
        xy[:, 0] += ch * f - sh * lt + iso * z[:, 3]
        xy[:, 1] += sh * f + ch * lt + iso * rng.standard_normal(m)
        states[use, :2] = xy
        states[use, 2] = wrap_rad(h1)
        states[use, 3] = v

    def _gap_var(self, gap_s: float) -> float:
        """Position variance (m^2) of the part of a step beyond ``coherence_s``."""
        return (self.cfg.gap_sigma_mps * gap_s) ** 2

    # --- smoothers ---
    def between_sigmas(self, dt: float) -> np.ndarray:
        """Std (forward, lateral, heading) of the blind between factor (:func:`between_sigmas`)."""
        return between_sigmas(dt, self.cfg, self.min_heading_sigma_rad)

    def between_mean(self, dt: float, speed_mps: float = 0.0) -> np.ndarray:
        """Mean relative pose (forward, lateral, heading) of the blind between factor: the
        step ``speed * min(dt, coherence_s)`` ahead (0 for the zero-mean factor)."""
        c, _ = split_dt(dt, self.cfg)
        return np.array([float(speed_mps) * c, 0.0, 0.0])

    def odometry_between(self, dt: float, step: OdometryStep, speed_mps: float = 0.0
                         ) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean (3,) and covariance (3, 3) in the earlier pose's frame (forward, lateral,
        heading) of the odometry factor of a step, or None when the step has nothing:
        the measured rotation; the measured displacement, or the measured direction with
        the length ``|speed| * min(dt, coherence_s)`` uninformative along it (the speed
        stays the blind factor's), or an uninformative translation."""
        if step is None or step.empty:
            return None
        cfg = self.cfg
        c, g = split_dt(dt, cfg)
        jit2 = cfg.jitter_sigma_m ** 2 + (cfg.gap_sigma_mps * g) ** 2
        cov = np.zeros((3, 3))
        mean = np.zeros(3)
        if step.has_rotation:
            mean[2] = step.dtheta_rad
            cov[2, 2] = max(step.sigma_theta_rad, 1e-4) ** 2
        else:
            cov[2, 2] = math.pi ** 2
        if step.has_displacement:
            mean[:2] = step.dpos_m
            cov[0, 0] = cov[1, 1] = step.sigma_xy_m ** 2 + (self._gap_var(g) if step.xy_holds_jitter else jit2)
        elif step.has_direction:
            length = abs(float(speed_mps)) * c
            u = np.array([math.cos(step.dir_rad), math.sin(step.dir_rad)])
            mean[:2] = length * u
            perp = jit2 + (max(length, cfg.jitter_sigma_m) * step.sigma_dir_rad) ** 2
            r = np.array([[u[0], -u[1]], [u[1], u[0]]])
            cov[:2, :2] = r @ np.diag([UNINFORMATIVE_SIGMA_M ** 2, perp]) @ r.T
        else:
            cov[0, 0] = cov[1, 1] = UNINFORMATIVE_SIGMA_M ** 2
        return mean, cov

    def odometry_consistent(self, step: OdometryStep, rel: np.ndarray) -> bool:
        """Gate of an odometry step against an estimate's relative pose ``rel`` (forward,
        lateral, heading change) in the earlier pose's frame: the rotation within
        ``odometry_gate_sigmas`` of ``sqrt(sigma_theta^2 + gate_slack^2)``, a metric
        displacement within as many ``sqrt(sigma_xy^2 + jitter^2 + slack_m^2)``, a
        direction (where the estimate moved at least 0.1 m) within as many of
        ``sqrt(sigma_dir^2 + gate_slack^2)``. A step that fails is left to the blind
        model (failure detection). ``odometry_gate_sigmas = 0``: no gate (every step agrees)."""
        cfg = self.cfg
        k = cfg.odometry_gate_sigmas
        if k <= 0:
            return True
        slack = math.radians(cfg.odometry_gate_slack_deg)
        if step.has_rotation:
            if abs(float(wrap_rad(rel[2] - step.dtheta_rad))) > k * math.hypot(step.sigma_theta_rad, slack):
                return False
        if step.has_displacement:
            d = math.hypot(rel[0] - step.dpos_m[0], rel[1] - step.dpos_m[1])
            jit = 0.0 if step.xy_holds_jitter else cfg.jitter_sigma_m ** 2
            if d > k * math.sqrt(step.sigma_xy_m ** 2 + jit + cfg.odometry_gate_slack_m ** 2):
                return False
        elif step.has_direction and math.hypot(rel[0], rel[1]) >= 0.1:
            e = abs(float(wrap_rad(math.atan2(rel[1], rel[0]) - step.dir_rad)))
            if e > k * math.hypot(step.sigma_dir_rad, slack):
                return False
        return True

    def local_speeds(self, poses: np.ndarray, t_s: np.ndarray, window_s: float) -> np.ndarray:
        """Per step i (i-1 -> i) the local forward speed of a trajectory (N, 3): the sum of
        the forward steps (each in its earlier pose's frame) over the steps within
        ``window_s`` of it, without crossing a gap (a step longer than ``coherence_s``),
        divided by their coherent time, clipped to ``[-reverse_max, speed_max]``; 0 for
        step 0 and for gaps. At the ends the window is one-sided: the speed there is the
        trajectory's own, so a factor with this mean does not pull the ends inward."""
        n = len(poses)
        out = np.zeros(n)
        if n < 2:
            return out
        cfg = self.cfg
        t = np.asarray(t_s, float)
        d = np.diff(poses[:, :2], axis=0)
        h = poses[:-1, 2]
        fwd = np.r_[0.0, np.cos(h) * d[:, 0] + np.sin(h) * d[:, 1]]
        dt = np.r_[0.0, np.maximum(np.diff(t), 0.0)]
        ok = (dt > 0) & (dt <= cfg.coherence_s)
        ok[0] = False
        seg = np.cumsum(~ok)  # steps of one coherent stretch share a segment id
        cf, cd = np.r_[0.0, np.cumsum(np.where(ok, fwd, 0.0))], np.r_[0.0, np.cumsum(np.where(ok, dt, 0.0))]
        tm = t - 0.5 * dt  # step time: the middle of the step
        lo = np.searchsorted(tm, tm - window_s, side="left")
        hi = np.searchsorted(tm, tm + window_s, side="right")
        # restrict to the step's own segment
        first = np.searchsorted(seg, seg, side="left")
        last = np.searchsorted(seg, seg, side="right")
        lo, hi = np.maximum(lo, first), np.minimum(hi, last)
        num, den = cf[hi] - cf[lo], cd[hi] - cd[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            v = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
        out = np.where(ok, np.clip(v, -cfg.reverse_max_mps, cfg.speed_max_mps), 0.0)
        return out

    # --- UKF ---
    def ukf_fx(self, x: np.ndarray, dt: float, step: OdometryStep | None = None) -> np.ndarray:
        """Mean motion of the UKF state (x, y, heading, v) (:func:`ukf_fx`); with odometry
        the heading turns by the measured change and the position moves by the measured
        displacement, or ``v * min(dt, coherence_s)`` in the measured direction."""
        if step is None or step.empty:
            return ukf_fx(x, dt, self.cfg)
        cfg = self.cfg
        c, _ = split_dt(dt, cfg)
        out = np.array(x, float)
        h = x[2]
        v = min(max(x[3], -cfg.reverse_max_mps), cfg.speed_max_mps)
        if step.has_displacement:
            f, lt = step.dpos_m
        elif step.has_direction:
            f, lt = abs(v) * c * math.cos(step.dir_rad), abs(v) * c * math.sin(step.dir_rad)
        else:
            f, lt = v * c, 0.0
        out[0] += f * math.cos(h) - lt * math.sin(h)
        out[1] += f * math.sin(h) + lt * math.cos(h)
        out[2] = wrap_rad(h + (step.dtheta_rad if step.has_rotation else 0.0))
        out[3] = v
        return out

    def ukf_process_cov(self, dt: float, step: OdometryStep | None = None) -> np.ndarray:
        """Additive process noise Q (4, 4) (:func:`ukf_process_cov`); with odometry the
        heading variance is the odometry's and, with a metric displacement, the position
        variance too."""
        q = ukf_process_cov(dt, self.cfg)
        if step is None or step.empty:
            return q
        if step.has_rotation:
            q[2, 2] = step.sigma_theta_rad ** 2
        if step.has_displacement:
            c, g = split_dt(dt, self.cfg)
            q[0, 0] = q[1, 1] = step.sigma_xy_m ** 2 + self.cfg.jitter_sigma_m ** 2 + self._gap_var(g)
        return q
