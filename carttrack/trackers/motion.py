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
"""
from __future__ import annotations

import math

import numpy as np

from ..angles import wrap_rad
from ..config import MotionConfig


def _reflect(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    span = hi - lo
    if span <= 0:
        return np.full_like(v, lo)
    y = np.mod(v - lo, 2 * span)
    return lo + np.where(y > span, 2 * span - y, y)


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
        spin = rng.random(p) < p_spin
        dh += spin * z[:, 4] * cfg.spin_sigma_rad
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
