"""Online (causal) particle filter over (x, y, heading, speed).

Per frame: propagate the particles with the cart motion model over the real elapsed
time, weight them by the tempered top-K mixture likelihood (with its outlier floor)
times the store map prior, resample (``filterpy.monte_carlo.systematic_resample``)
when the effective sample size drops below ``resample_ess_frac * particles``, and
output the weighted mean (circular mean for the heading) and covariance.

Recovery: the filter compares the marginal likelihood of the particle set,
``log sum_i w_i p(z | x_i)``, with the best the frame could give,
``max_k log p(z | c_k)`` at its own candidates. When the particles explain the frame
far worse (log ratio below ``reseed_log_ratio``) for ``reseed_patience_s`` seconds
of frames whose inlier probability is at least ``reseed_min_inlier_prob`` (confident
matches only: a stretch of low-similarity frames, e.g. while the cart turns in front
of a blank wall, is coasted through), or right after a time gap (longer than
``motion.coherence_s``: the cart may be anywhere) on the first frame, or the first
confident frame, that the particles do not explain, it is lost: it resamples, re-draws
``reseed_fraction`` of the particles from the frame's candidates (sensor resetting) and
weights the new set by the frame's likelihood (which the resampling already used: a
deliberately sharpened update, see :meth:`ParticleFilter._reseed`). A single confident
wrong match is not enough to trigger it; a kidnapped cart is.

The initial particles are drawn around the first frame's candidates with
``init_sigma_m`` / ``init_sigma_heading_deg`` (and ``init_map_frac`` of them over the map).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..angles import wrap_rad
from ..config import PFConfig, config_hash
from ..measurement import Measurements, Trajectory
from .common import frame_dt
from .initiator import CandidateInitiator, Initiator
from .map_prior import MapPrior
from .measurement_models import FrameTerms, MeasurementModel
from .motion import CartMotionModel, odometry_steps
from .resampler import SystematicResampler, legacy_stream


@dataclass
class PFResult:
    pos_m: np.ndarray       # (N, 2)
    heading_rad: np.ndarray  # (N,)
    cov: np.ndarray         # (N, 3, 3)
    speed_mps: np.ndarray   # (N,) weighted mean speed state
    ess: np.ndarray         # (N,) effective sample size after the update
    log_ratio: np.ndarray   # (N,) log p(z | particles) - max_k log p(z | c_k)
    reseeded: np.ndarray    # (N,) bool


class _PoseStats:
    """The filter's per-frame output (weighted mean, circular mean heading, covariance,
    mean speed) computed for blocks of frames at once: the particles and weights of up
    to ``block`` frames are kept, then reduced together (vectorised over frames; 16
    frames of 1,000 particles stay in the L2 cache: 2x faster than 128 under load,
    the same values, each frame's reduction being its own). The
    particles' ``(cos, sin)`` of the heading may be handed in with them (the likelihood
    computed them already); the circular mean is then the same as
    :func:`~carttrack.angles.circular_mean_rad` of the headings, bit for bit."""

    def __init__(self, pos, head, cov, speed, particles: int, block: int = 16):
        self.out = (pos, head, cov, speed)
        self.x = np.empty((block, particles, 4))
        self.w = np.empty((block, particles))
        self.trig = np.empty((block, particles, 2))
        self.first = 0
        self.used = 0

    def add(self, i: int, X: np.ndarray, w: np.ndarray, trig: np.ndarray | None = None) -> None:
        if self.used == len(self.x):
            self.flush()
        if self.used == 0:
            self.first = i
        self.x[self.used] = X
        self.w[self.used] = w
        if trig is None:
            np.cos(X[:, 2], out=self.trig[self.used, :, 0])
            np.sin(X[:, 2], out=self.trig[self.used, :, 1])
        else:
            self.trig[self.used] = trig
        self.used += 1

    def flush(self) -> None:
        b = self.used
        if b == 0:
            return
        pos, head, cov, speed = self.out
        x, w = self.x[:b], self.w[:b] / self.w[:b].sum(axis=1, keepdims=True)
        sl = slice(self.first, self.first + b)
        wr = w[:, None, :]                                   # (b, 1, P)
        mu = (wr @ x[..., :2])[:, 0]
        # circular mean, as circular_mean_rad(x[..., 2], w, axis=1) computes it
        h = np.arctan2(np.sum(w * self.trig[:b, :, 1], axis=1), np.sum(w * self.trig[:b, :, 0], axis=1))
        r = np.empty((b, x.shape[1], 3))
        # per coordinate: a (b, P, 2) array broadcast against (b, 1, 2) runs the inner loop over 2 elements
        for d in range(2):
            np.subtract(x[..., d], mu[:, d, None], out=r[..., d])
        r[..., 2] = wrap_rad(x[..., 2] - h[:, None])
        pos[sl], head[sl] = mu, h
        cov[sl] = (r * w[..., None]).transpose(0, 2, 1) @ r
        speed[sl] = (wr @ x[..., 3:4])[:, 0, 0]
        self.used = 0


class ParticleFilter:
    """A composition: the motion model (propagation, with the step's odometry), the
    measurement model, the map prior, the initiator (initial particles, re-seeding) and
    the resampler (a fresh :class:`~carttrack.trackers.resampler.SystematicResampler`
    per run, seeded from the filter's generator)."""

    name = "pf"

    def __init__(self, cfg: PFConfig, model: MeasurementModel, map_prior: MapPrior, seed: int = 0,
                 motion: CartMotionModel | None = None, initiator: Initiator | None = None):
        self.cfg = cfg
        self.model = model
        self.map = map_prior
        self.seed = int(seed)
        self.config_hash = config_hash(cfg)
        self.motion = motion if motion is not None else CartMotionModel(cfg.motion)
        self.initiator = initiator if initiator is not None else CandidateInitiator(cfg.pf, cfg.motion, map_prior)

    @property
    def source_tag(self) -> str:
        return f"pf-{self.config_hash}"

    def _log_weight(self, terms: FrameTerms, i: int, xy: np.ndarray, h: np.ndarray,
                    trig: np.ndarray | None = None) -> np.ndarray:
        ll = terms.loglik(i, xy, h, trig)
        if not self.map.is_flat:
            ll += self.map.log_prob(xy)
        return ll

    def _best_candidate_loglik(self, terms: FrameTerms) -> np.ndarray:
        """max_k log p(z_i | c_ik) (with the map prior) over each frame's valid candidates
        (N,): the best a frame could give, for the lost test; vectorised over frames."""
        n, kk = terms.valid.shape
        out = np.full(n, -np.inf)
        for k in range(kk):
            xy, h = terms.pos_m[:, k], terms.heading_rad[:, k]
            ll = terms.path_loglik(xy, h)
            if not self.map.is_flat:
                ll = ll + self.map.log_prob(xy)
            out = np.where(terms.valid[:, k], np.maximum(out, ll), out)
        return out

    # --- the filter ---------------------------------------------------------------------------
    def run(self, meas: Measurements, terms: FrameTerms | None = None) -> PFResult:
        n = len(meas)
        terms = terms if terms is not None else self.model.prepare(meas)
        pc, mc = self.cfg.pf, self.cfg.motion
        rng = np.random.default_rng(self.seed)
        P = pc.particles
        pos = np.zeros((n, 2))
        head = np.zeros(n)
        cov = np.zeros((n, 3, 3))
        speed = np.zeros(n)
        ess_out = np.zeros(n)
        ratio_out = np.zeros(n)
        reseeded = np.zeros(n, bool)
        if n == 0:
            return PFResult(pos, head, cov, speed, ess_out, ratio_out, reseeded)
        dts = frame_dt(meas.t_s)
        n_reseed = int(round(pc.reseed_fraction * P))
        lost_s = 0.0
        gap = False
        pin = np.exp(np.logaddexp.reduce(terms.logw, axis=1))  # P(some candidate is right), per frame
        confident_all = pin >= pc.reseed_min_inlier_prob
        lbest_all = self._best_candidate_loglik(terms)
        log_p = -math.log(P)
        stats = _PoseStats(pos, head, cov, speed, P)
        resample = SystematicResampler(legacy_stream(int(rng.integers(0, 2 ** 32))))
        steps = odometry_steps(meas.odometry, n)
        X = self.initiator.initial(terms, rng=rng, meas=meas)
        flat_logw = np.full(P, log_p)  # the weights after a resampling (never written in place: shared)
        logw = flat_logw
        trig = np.empty((P, 2))  # (cos, sin) of the particles' headings, for the likelihood and the output
        for i in range(n):
            dt = dts[i]
            if i > 0:
                self.motion.propagate(X, dt, rng, steps[i])
            np.cos(X[:, 2], out=trig[:, 0])
            np.sin(X[:, 2], out=trig[:, 1])
            ll = self._log_weight(terms, i, X[:, :2], X[:, 2], trig)
            lw = logw + ll
            mx = lw.max()
            lw -= mx
            np.maximum(lw, -700.0, out=lw)  # exp(-700) ~ 1e-304 is nothing next to the max (1): no underflow path
            w = np.exp(lw)
            tot = w.sum()
            lz = mx + math.log(tot)
            w /= tot
            ratio = lz - lbest_all[i]
            ratio_out[i] = ratio
            ess = 1.0 / (w @ w)
            ess_out[i] = ess
            after_gap = dt > mc.coherence_s
            if after_gap:
                gap = True  # stays pending until a confident frame re-seeds or the track explains a frame
            confident = confident_all[i]
            explained = ratio >= pc.reseed_log_ratio
            if not explained and confident:
                lost_s += dt
            elif explained:
                lost_s = 0.0
                if confident:
                    gap = False
            # after a gap the cart may be anywhere: take a confident frame's candidates as proposals
            lost = (after_gap and not explained) or (
                confident and (gap or (not explained and lost_s >= pc.reseed_patience_s)))
            if lost and n_reseed > 0:
                X, w = self._reseed(terms, i, X, logw, ll, n_reseed, rng, resample)
                reseeded[i] = True
                lost_s = 0.0
                gap = False
            stats.add(i, X, w, None if reseeded[i] else trig)  # a re-seed changed the particles
            if reseeded[i] or ess < pc.resample_ess_frac * P:
                # ``take`` along the rows: the same particles as ``X[idx]``, ~10x faster for (P, 4)
                X = X.take(resample(w), axis=0)
                logw = flat_logw
            else:
                logw = np.log(np.maximum(w, 1e-300))
        stats.flush()
        return PFResult(pos, head, cov, speed, ess_out, ratio_out, reseeded)

    def _reseed(self, terms: FrameTerms, i: int, X: np.ndarray, logw: np.ndarray, ll: np.ndarray, n_new: int,
                rng, resample) -> tuple[np.ndarray, np.ndarray]:
        """Sensor resetting on frame i: resample the particles by their posterior weights
        (``logw + ll``: the frame's likelihood ``ll`` already applied), re-draw ``n_new``
        of them from the frame's candidates, and weight the whole new set by the frame's
        likelihood. Returns the particles and their normalised weights.

        The frame's likelihood is thus counted twice on a re-seed frame (the survivors
        were drawn by it, the new particles from its candidates, and all are weighted by
        it again): a deliberately sharpened update that commits a lost filter to the
        frame's best-explained poses. Counting it once was measured worse on the
        synthetic store's leave-one-video-out (evaluation/results_tracker_speed.md:
        pooled mean error 0.38 m -> 0.65 m with uniform weights after the re-draw,
        0.70 m with survivors drawn by their prior weights), so it stays, stated here."""
        P = len(X)
        lw = logw + ll
        X = X.take(resample(np.exp(lw - lw.max())), axis=0)
        repl = rng.choice(P, n_new, replace=False)
        X[repl] = self.initiator.reseed(terms, i, n_new, rng)
        lw = self._log_weight(terms, i, X[:, :2], X[:, 2])
        w = np.exp(lw - lw.max())
        return X, w / w.sum()

    def track(self, measurements: Measurements) -> Trajectory:
        r = self.run(measurements)
        return Trajectory(measurements.names, np.asarray(measurements.t_s, float).copy(), r.pos_m, r.heading_rad,
                          r.cov, source=f"{measurements.source}/{self.source_tag}",
                          extra={"tracker": "pf", "config_hash": self.config_hash, "seed": self.seed,
                                 "measurement_model": self.model.params(), "calibration": self.model.info,
                                 "speed_mps": r.speed_mps, "ess": r.ess, "reseeded": r.reseeded,
                                 "log_ratio": r.log_ratio})
