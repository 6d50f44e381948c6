"""The most likely sequence of candidates (Viterbi over the top-K lists).

A second, global start for the offline smoother. The particle filter is causal: when
a confident look-alike captures it, or when it misses a turn while the inlier
probability is low, it can stay on a wrong track for tens of seconds although the
right candidates are in the top-K lists all along. The smoother's EM only refines
its start locally. This module picks one candidate per frame by dynamic programming
over the whole video, which needs no start at all:

* hidden state of frame i: which of its valid candidates is the cart's pose, or
  "outlier" (none of them is);
* emission of candidate k: the tempered mixture term at the candidate's own pose,
  ``power_i * log(pi_in w_k N(c_k; c_k, Sigma))`` (the inlier probability, the
  softmax weight and the peak density, see :mod:`carttrack.trackers.measurement_models`);
  of an outlier frame: its tempered floor ``power_i * log((1 - pi_in) f_floor)``;
* transition from candidate j of frame a to candidate k of frame b > a, skipping the
  ``b - a - 1 < max_skip`` outlier frames in between: the relative pose (forward,
  lateral, heading change, in j's frame) under the smoother's zero-mean between-factor
  noise for the elapsed time (:func:`carttrack.trackers.motion.between_sigmas`)
  widened by both candidates' measurement noise, mixed with a uniform "break"
  density (the cart was kidnapped, or the track is unrelated)::

      log[(1 - break_prob) N(rel; 0, S(t_b - t_a)) + break_prob * f_floor]

  so a short run of wrong candidates is skipped as outliers (their floors) rather
  than followed, and a consistent run of right candidates beats an isolated
  confident look-alike. A path may start and end anywhere (earlier / later frames
  outliers).

With odometry (``Measurements.odometry``) the heading change of a transition whose
steps all have a measured rotation is rather the sum of those rotations:
``log[(1 - q) N(dh; sum dtheta, var) + q N(dh; 0, blind var)]`` with ``q =
motion.odometry_outlier_prob`` (a wrong odometry step cannot force a wrong path).

O(N S K^2) time for S = ``max_skip``, O(N K + S BLOCK K^2) memory.
"""
from __future__ import annotations

import math

import numpy as np

from ..angles import wrap_rad
from ..config import MotionConfig
from ..odometry import Odometry
from .measurement_models import LOG2PI, FrameTerms
from .motion import between_sigmas

VERY_UNLIKELY = -1e9  # emission of an invalid candidate (finite: keeps argmax well defined)
BLOCK = 1024          # frames whose transitions are computed at once (memory: skip * BLOCK * K^2 floats)


def candidate_sequence(terms: FrameTerms, t_s: np.ndarray, motion: MotionConfig, break_prob: float,
                       log_floor_density: float, min_heading_sigma_rad: float = 0.0,
                       max_skip: int = 10, odometry: Odometry | None = None) -> np.ndarray:
    """Index of the chosen candidate per frame (N,), -1 for a frame declared an
    outlier, by Viterbi (see the module doc). A transition may skip up to
    ``max_skip - 1`` outlier frames; each skipped frame scores its outlier floor."""
    n, kk = terms.valid.shape if len(terms) else (0, 0)
    out = np.full(n, -1, dtype=int)
    if n == 0 or not terms.valid.any():
        return out
    t = np.asarray(t_s, float)
    p = terms.power
    # inlier emission: the tempered mixture term of candidate k at its own pose; outlier: the floor
    if terms.isotropic:
        with np.errstate(divide="ignore"):
            e_in = terms.logc_pos + math.log(terms.c_vm + terms.c_unif)
        # one measurement variance for every candidate: (N, 1), broadcast (the transition
        # variances are then per frame pair, not per candidate pair)
        mvar_pos = np.full((n, 1), 1.0 / terms.inv_sp2)
        mvar_h = np.full((n, 1), 1.0 / terms.inv_sh2)
    else:
        e_in = terms.logw + terms.log_norm
        cov = np.linalg.inv(terms.inv_cov)
        mvar_pos = 0.5 * (cov[..., 0, 0] + cov[..., 1, 1])
        mvar_h = cov[..., 2, 2]
    e_in = np.where(terms.valid & np.isfinite(e_in), e_in * p[:, None], VERY_UNLIKELY)
    e_out = terms.logfloor * p
    c_out = np.concatenate([[0.0], np.cumsum(e_out)])  # sum of e_out[a:b] = c_out[b] - c_out[a]
    log_break = math.log(break_prob) + log_floor_density
    log_keep = math.log1p(-break_prob)
    skip = max(int(max_skip), 1)
    # a path may start at any frame (earlier frames outliers) and end at any frame (later ones outliers)
    score = e_in + c_out[:-1, None] + log_floor_density
    back_i = np.full((n, kk), -1, dtype=int)
    back_k = np.full((n, kk), -1, dtype=int)
    cols = np.arange(kk)
    odo = None
    if odometry is not None and odometry.has_rotation.any():
        known = odometry.has_rotation
        # cumulative sums over steps: sum of steps a+1..b = c[b] - c[a]; a span is measured when no step is missing
        odo = (np.cumsum(np.where(known, odometry.dtheta_rad, 0.0)),
               np.cumsum(np.where(known, odometry.sigma_theta_rad, 0.0) ** 2), np.cumsum(~known),
               float(motion.odometry_outlier_prob))
    # one transition buffer for every block: a fresh (skip, BLOCK, K, K) array per block costs its
    # page faults each time (8 MB for K = 10), more than filling it
    buf = np.empty((skip, min(BLOCK, n - 1), kk, kk))
    for b0 in range(1, n, BLOCK):
        b1 = min(b0 + BLOCK, n)
        trans = _transitions(terms, t, b0, b1, skip, motion, min_heading_sigma_rad, mvar_pos, mvar_h, c_out,
                             log_keep, log_break, odo, out=buf)
        for b in range(b0, b1):
            m = min(skip, b)
            # (m,) earlier frames b-1, b-2, ..., b-m: score[a] as a reversed slice (the same rows as
            # the index array b - arange(1, m + 1), without a gather)
            a = b - np.arange(1, m + 1)
            tot = (score[b - 1::-1][:m, :, None] + trans[:m, b - b0]).reshape(-1, kk)  # over (offset, candidate)
            j = np.argmax(tot, axis=0)
            cand = tot[j, cols] + e_in[b]
            better = cand > score[b]
            score[b] = np.where(better, cand, score[b])
            back_i[b] = np.where(better, a[j // kk], -1)
            back_k[b] = np.where(better, j % kk, -1)
    final = score + (c_out[-1] - c_out[1:])[:, None]
    i, k = np.unravel_index(int(np.argmax(final)), final.shape)
    while i >= 0:
        out[i] = k
        i, k = int(back_i[i, k]), int(back_k[i, k])
    return out


def _transitions(terms: FrameTerms, t: np.ndarray, b0: int, b1: int, skip: int, motion: MotionConfig,
                 min_heading_sigma_rad: float, mvar_pos, mvar_h, c_out, log_keep: float,
                 log_break: float, odo=None, out: np.ndarray | None = None) -> np.ndarray:
    """Transition log-densities into frames [b0, b1) from each of their ``skip``
    predecessors, (skip, b1 - b0, K_prev, K) (-inf before the first frame), including
    the outlier floors of the frames skipped in between. ``out``: a buffer of at least
    (skip, b1 - b0, K, K) to write them into (its first ``b1 - b0`` frames are returned)."""
    kk = terms.valid.shape[1]
    if out is None:
        out = np.empty((skip, b1 - b0, kk, kk))
    out = out[:, :b1 - b0]
    for off in range(1, skip + 1):
        bs = np.arange(max(b0, off), b1)
        if max(b0, off) > b0:  # frames without a predecessor this far back
            out[off - 1, :max(b0, off) - b0] = -np.inf
        if len(bs) == 0:
            continue
        dts = np.round(t[bs] - t[bs - off], 3)
        uniq, inv = np.unique(dts, return_inverse=True)
        sig = np.array([between_sigmas(float(d), motion, min_heading_sigma_rad) for d in uniq])[inv]  # (M, 3)
        pa, pb = terms.pos_m[bs - off], terms.pos_m[bs]
        ha, hb = terms.heading_rad[bs - off], terms.heading_rad[bs]
        # the step (M, K_prev, K) per coordinate (contiguous, not the strided halves of one (..., 2) array)
        dx = pb[:, None, :, 0] - pa[:, :, None, 0]
        dy = pb[:, None, :, 1] - pa[:, :, None, 1]
        c, sn = np.cos(ha)[..., None], np.sin(ha)[..., None]
        fwd = c * dx + sn * dy
        lat = -sn * dx + c * dy
        dh = wrap_rad(hb[:, None, :] - ha[:, :, None])
        mp = mvar_pos[bs - off][..., None] + mvar_pos[bs][:, None, :]
        vp = sig[:, 0, None, None] ** 2 + mp
        vl = sig[:, 1, None, None] ** 2 + mp
        vh = sig[:, 2, None, None] ** 2 + mvar_h[bs - off][..., None] + mvar_h[bs][:, None, :]
        # -0.5 * (fwd^2 / vp + lat^2 / vl + dh^2 / vh) - 0.5 * (log(vp vl vh) + 3 log 2 pi), the same
        # operations in the same order, in place (the position part is kept for the odometry's mixture)
        q_pos = fwd * fwd
        q_pos /= vp
        tmp = lat * lat
        tmp /= vl
        q_pos += tmp
        lg = dh * dh
        lg /= vh
        lg += q_pos
        lg *= -0.5
        lg -= 0.5 * (np.log(vp * vl * vh) + 3 * LOG2PI)
        if odo is not None:
            csum, cvar, cmiss, q = odo
            span = (cmiss[bs] - cmiss[bs - off]) == 0                            # (M,) every step measured
            if span.any() and q < 1.0:
                mh = mvar_h[bs - off][..., None] + mvar_h[bs][:, None, :]
                vo = (cvar[bs] - cvar[bs - off])[:, None, None] + mh
                r = wrap_rad(dh - (csum[bs] - csum[bs - off])[:, None, None])
                l_pos = -0.5 * q_pos - 0.5 * (np.log(vp * vl) + 2 * LOG2PI)
                l_odo = -0.5 * r * r / vo - 0.5 * (np.log(vo) + LOG2PI)
                l_blind = -0.5 * dh * dh / vh - 0.5 * (np.log(vh) + LOG2PI)
                mixed = l_pos + (np.logaddexp(math.log1p(-q) + l_odo, math.log(q) + l_blind) if q > 0 else l_odo)
                lg = np.where(span[:, None, None], mixed, lg)
        skipped = (c_out[bs] - c_out[bs - off + 1])[:, None, None]
        lg += log_keep
        dst = out[off - 1, bs[0] - b0:]
        np.logaddexp(lg, log_break, out=dst)
        dst += skipped
    return out


def sequence_poses(terms: FrameTerms, chosen: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """(N, 3) poses of the chosen candidates; frames without one (-1) are linearly
    interpolated in time (heading along the shorter arc), ends held."""
    n = len(chosen)
    ok = np.nonzero(chosen >= 0)[0]
    out = np.zeros((n, 3))
    if len(ok) == 0:
        return out
    out[ok, :2] = terms.pos_m[ok, chosen[ok]]
    out[ok, 2] = terms.heading_rad[ok, chosen[ok]]
    miss = np.nonzero(chosen < 0)[0]
    if len(miss):
        t = np.asarray(t_s, float)
        for d in range(2):
            out[miss, d] = np.interp(t[miss], t[ok], out[ok, d])
        h = np.unwrap(out[ok, 2])
        out[miss, 2] = wrap_rad(np.interp(t[miss], t[ok], h))
    return out
