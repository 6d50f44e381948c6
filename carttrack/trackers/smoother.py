"""Offline and fixed-lag smoothing with gtsam.

Factor graph: one ``Pose2`` per frame; between consecutive frames a zero-mean
``BetweenFactorPose2`` whose (forward, lateral, heading) sigmas grow with the real
elapsed time (:func:`carttrack.trackers.motion.between_sigmas`: a cart moves along
its heading, little sideways); per frame at most one ``PriorFactorPose2`` from the
candidates, with a robust kernel (``gtsam.noiseModel.Robust``: Cauchy by default).
The map prior is not in the graph (it enters through the particle-filter start).
With ``smoother.motion_prior = "wnoa"`` each frame also has a velocity state and the
coherent steps get gtsam's constant-velocity prior (``WnoaMotionFactorPose2``) instead
of the between factor (:class:`_Factors`); the odometry factors stay as they are.

Starts (``smoother.sequence_start``): the particle filter's trajectory and the most
likely candidate sequence (:mod:`carttrack.trackers.sequence`, Viterbi over the top-K
lists). Each is iterated ``smoother.sequence_select_rounds`` rounds; the one with the
lower negative log posterior (:meth:`SmootherTracker.objective`: the exact mixture
likelihood, the between factors and a penalty on backward motion) goes on to
``smoother.iterations`` rounds. The starts advance round by round; with
``smoother.sequence_early_drop`` a start that cannot catch up before the choice (its
objective trails by more than ``sequence_drop_margin`` plus its last round's gain times
the selection rounds left) is dropped early: the leader's rounds are the same, so the
result is the same wherever the dropped start would have lost (with odometry the
sequence start is dropped after round 2 on every real video without verification:
``evaluation/results_tracker_speed.md``). The causal PF can lose the cart for tens of seconds
(a confident look-alike, a turn missed while the inlier probability is low) and a
local EM cannot leave that basin; the sequence has no start to lose.

Data association, iterated from a start (``smoother.iterations`` rounds of: associate
at the current estimate, optimise with gtsam's Levenberg-Marquardt, or with its
dogleg optimizer where ``smoother.optimizer = "dogleg"``: :func:`optimizer_params`):

* ``association = "em"`` (default): each frame gets one factor equal (up to a
  constant) to the responsibility-weighted sum of its candidates' Gaussian factors,
  responsibilities ``p(candidate k | x)`` against the outlier floor (and, for the
  heading, against the heading-outlier part); a frame whose inlier responsibility is
  below ``min_responsibility`` gets none. Stops when no pose moves more than
  ``tolerance``.
* ``association = "max-mixture"``: each frame's factor is the single most likely
  component at the current estimate, or none when the outlier floor is more likely;
  stops when the association no longer changes.

Per-frame covariances are the marginals of the final graph (gtsam's Bayes tree,
rotated from each pose's local frame into (x, y, heading)).

Any length: gtsam eliminates the chain in frame order up to
:data:`CHAIN_ORDER_MAX_FRAMES` frames and in a nested-dissection order beyond
(:func:`elimination_ordering`): the same solution, with an elimination tree log2(N)
levels deep instead of N (gtsam recurses once per level: ~90,000 frames in frame order
overflow an 8 MB stack). Time and memory grow linearly with the length.

Unary factors are tempered by the per-frame ``likelihood_power`` (information times
the power), like the particle filter's likelihood.

Fixed-lag variant (tracker ``fixedlag``): the same factors fed frame by frame to
gtsam's ``IncrementalFixedLagSmoother`` (iSAM2) or ``BatchFixedLagSmoother`` with a
window of ``fixedlag.lag_s`` seconds. Association (one EM or max-mixture step) uses
the causal particle filter's estimate of the new frame; a frame's output is its
smoothed estimate just before it leaves the window, i.e. with ``lag_s`` seconds of
look-ahead (output delay ``lag_s``); its covariance is the smoother's marginal then.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from ..angles import wrap_rad
from ..config import SmootherConfig, config_hash
from ..measurement import Measurements, Trajectory
from .common import ensure_psd
from .map_prior import MapPrior
from .measurement_models import FrameTerms, MeasurementModel
from .factor_graph import _Factors, _poses, elimination_ordering, local_to_global_cov, optimizer_params, velocities_of, \
    velocity_key
from .motion import CartMotionModel
from .pf import ParticleFilter, PFResult
from .sequence import candidate_sequence, sequence_poses

@dataclass
class SmoothResult:
    est: np.ndarray            # (N, 3) poses
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    chosen: np.ndarray         # (N,) candidate per frame, -1: outlier
    rounds: int
    converged: bool
    objective: float           # negative log posterior (SmootherTracker.objective)


def cleaned(measurements: Measurements, motion: CartMotionModel) -> Measurements:
    """``measurements`` with the odometry the smoothers use (:meth:`CartMotionModel.clean`:
    spikes rejected), for the particle filter that starts them: a start that followed the
    odometry's spikes would lie in another basin than the graph's own factors."""
    od = motion.clean(measurements.odometry)
    return measurements if od is measurements.odometry else replace(measurements, odometry=od)


class PFSequenceStart:
    """The smoother's start (``smoother.sequence_start``): the causal particle filter's
    trajectory (run with the same measurements and odometry) and the most likely
    candidate sequence (:mod:`carttrack.trackers.sequence`, Viterbi over the top-K
    lists, with the odometry's heading changes). Returns the starts by name and the
    particle filter's result."""

    def __init__(self, pf: ParticleFilter, cfg: SmootherConfig, log_floor_density: float):
        self.pf = pf
        self.cfg = cfg
        self.log_floor_density = float(log_floor_density)

    def __call__(self, measurements: Measurements, terms: FrameTerms) -> tuple[dict[str, np.ndarray], PFResult]:
        pf = self.pf.run(cleaned(measurements, self.pf.motion), terms)
        out = {"pf": np.column_stack([pf.pos_m, pf.heading_rad])}
        sc = self.cfg.smoother
        if sc.sequence_start and len(measurements) > 1:
            chosen = candidate_sequence(terms, measurements.t_s, self.cfg.motion, sc.sequence_break_prob,
                                        self.log_floor_density, math.radians(sc.min_heading_sigma_deg),
                                        odometry=self.pf.motion.clean(measurements.odometry))
            out["sequence"] = sequence_poses(terms, chosen, measurements.t_s)
        return out, pf


class _Rounds:
    """The association rounds of :meth:`SmootherTracker.smooth` from one start, one
    :meth:`step` at a time (so that several starts can be advanced round by round and
    compared between rounds: :meth:`SmootherTracker.track`); :meth:`result` at any
    point is what ``smooth`` returns after that many rounds, and stepping on after it
    continues the same iteration, bit for bit."""

    def __init__(self, tracker: "SmootherTracker", meas: Measurements, terms: FrameTerms, init: np.ndarray,
                 fac: "_Factors", init_velocities: np.ndarray | None = None):
        self.tracker, self.meas, self.terms, self.fac = tracker, meas, terms, fac
        self.n = len(meas)
        self.sc = tracker.cfg.smoother
        self.weak = fac.weak(0, init[0])  # numerical anchor only: not part of the objective
        self.est = init.copy()
        self.chosen = None
        self.optimizer, self.params = optimizer_params(self.sc, elimination_ordering(self.n, velocities=fac.wnoa))
        self.rounds = 0
        self.converged = False
        self.values = fac.values(self.est, init_velocities)
        self.graph = gtsam.NonlinearFactorGraph(fac.motion_graph(self.est))
        self.graph.add(self.weak)
        self._result = None

    def step(self) -> bool:
        """One more round; False (and nothing done) once converged."""
        if self.converged:
            return False
        sc, fac, terms, est = self.sc, self.fac, self.terms, self.est
        self.rounds += 1
        self._result = None
        # the motion factors at the current estimate (local speeds, odometry gate), the weak anchor
        g = gtsam.NonlinearFactorGraph(fac.motion_graph(est))
        g.add(self.weak)
        if sc.association == "em":
            for f in fac.em_unaries(est, sc.min_responsibility).values():
                g.add(f)
        else:
            k, inlier = terms.best_component(est[:, :2], est[:, 2])
            sel = np.where(inlier, k, -1)
            if self.chosen is not None and np.array_equal(sel, self.chosen):
                # converged: ``graph`` stays the one ``values`` optimise, with its unaries (the
                # marginals of the motion factors alone would ignore every measurement)
                self.converged = True
                return True
            self.chosen = sel
            for i in np.nonzero(sel >= 0)[0]:
                g.add(fac.unary(int(i), int(sel[i])))
        self.graph = g
        self.values = self.optimizer(g, self.values, self.params).optimize()
        new = _poses(self.values, self.n)
        step = max(np.abs(new[:, :2] - est[:, :2]).max(), np.abs(wrap_rad(new[:, 2] - est[:, 2])).max())
        self.est = new
        if sc.association == "em" and step < sc.tolerance:
            self.converged = True
        return True

    def result(self) -> "SmoothResult":
        """The smoothing result after the rounds run so far (its objective computed once)."""
        if self._result is None:
            chosen = self.chosen
            if chosen is None:
                k, inlier = self.terms.best_component(self.est[:, :2], self.est[:, 2])
                chosen = np.where(inlier, k, -1)
            objective = self.tracker.objective(self.terms, self.est, self.meas.t_s, self.values,
                                               self.fac.motion_graph(self.est, gate=False))
            self._result = SmoothResult(self.est, self.graph, self.values, chosen, self.rounds, self.converged,
                                        objective)
        return self._result


class SmootherTracker:
    """A composition: the motion model (between and odometry factors), the measurement
    model (unaries), and the start (:class:`PFSequenceStart`)."""

    name = "smoother"

    def __init__(self, cfg: SmootherConfig, model: MeasurementModel, map_prior: MapPrior, seed: int = 0,
                 motion: CartMotionModel | None = None, start: PFSequenceStart | None = None):
        self.cfg = cfg
        self.model = model
        self.map = map_prior
        self.seed = int(seed)
        self.config_hash = config_hash(cfg)
        self.motion = motion if motion is not None else CartMotionModel(
            cfg.motion, math.radians(cfg.smoother.min_heading_sigma_deg))
        self.start = start if start is not None else PFSequenceStart(
            ParticleFilter(cfg, model, map_prior, seed, motion=CartMotionModel(cfg.motion)), cfg,
            model.log_floor_density)

    @property
    def pf(self) -> ParticleFilter:
        return self.start.pf

    def factors(self, measurements: Measurements, terms: FrameTerms) -> "_Factors":
        return _Factors(self.cfg, terms, measurements.t_s, self.motion,
                        self.motion.steps(measurements.odometry, len(measurements)))

    def _extra(self, **kw) -> dict:
        return {"tracker": self.name, "config_hash": self.config_hash, "seed": self.seed,
                "measurement_model": self.model.params(), "calibration": self.model.info, **kw}

    def smooth(self, meas: Measurements, terms: FrameTerms, init: np.ndarray,
               max_rounds: int | None = None, factors: "_Factors | None" = None,
               init_velocities: np.ndarray | None = None) -> "SmoothResult":
        """EM / max-mixture smoothing from ``init`` (N, 3), at most ``max_rounds``
        association rounds (default ``smoother.iterations``): the poses, the final graph
        and values, the chosen candidate per frame (-1: outlier), the rounds run, whether
        it converged, and the final objective (:meth:`objective`). Calling it again from
        a result's poses (and, with ``smoother.motion_prior = "wnoa"``, its velocities:
        :func:`velocities_of`) continues the same iteration. ``factors`` (of this
        sequence) may be passed to reuse its between factors."""
        fac = factors if factors is not None else self.factors(meas, terms)
        it = _Rounds(self, meas, terms, init, fac, init_velocities)
        for _ in range(self.cfg.smoother.iterations if max_rounds is None else max_rounds):
            if not it.step():
                break
        return it.result()

    def covariances(self, r: "SmoothResult") -> np.ndarray | None:
        """Per-frame (x, y, heading) covariances (``smoother.marginals``): the marginals
        of the final graph linearised at the estimate, from gtsam's Bayes tree eliminated
        in :func:`elimination_ordering` (what ``gtsam.Marginals`` computes, without its
        COLAMD order, whose tree is as deep as a long chain)."""
        if not self.cfg.smoother.marginals:
            return None
        n = len(r.est)
        tree = r.graph.linearize(r.values).eliminateMultifrontal(
            elimination_ordering(n, velocities=r.values.exists(velocity_key(0))))
        cov = np.empty((n, 3, 3))
        for i in range(n):
            cov[i] = tree.marginalCovariance(i)
        return ensure_psd(local_to_global_cov(cov, r.est[:, 2]))

    def objective(self, terms: FrameTerms, est: np.ndarray, t_s: np.ndarray, values: gtsam.Values | None = None,
                  motion: gtsam.NonlinearFactorGraph | None = None) -> float:
        """Negative log posterior of a trajectory ``est`` (N, 3), up to a constant, under
        the exact models rather than the approximations optimised by gtsam: the motion
        (between and odometry) factors' error (odometry under its robust kernel, every
        step: the gate only selects what is optimised) plus the backward-motion penalty
        (:func:`carttrack.trackers.motion.reverse_penalty`: the cart's forward step is a
        split normal, the between factor its symmetric approximation), minus the tempered
        mixture log-likelihood of every frame (not its robust Gaussian approximation).
        A function of the trajectory alone: the same for every start (the weak prior
        that anchors each start's graph is not part of it). ``values`` (``est`` as gtsam
        Values) and ``motion`` (the between factors) may be passed to save building them.
        With ``smoother.motion_prior = "wnoa"`` the motion factors also hold the velocity
        states: ``values`` then carries them (the optimised ones, as :meth:`smooth` passes);
        without ``values`` they are :meth:`_Factors.velocities` of ``est``."""
        fac = None
        if motion is None:
            fac = _Factors(self.cfg, terms, t_s, self.motion)
            motion = fac.motion_graph(est, gate=False)
        if values is None:
            values = (fac if fac is not None else _Factors(self.cfg, terms, t_s, self.motion)).values(est)
        return (float(motion.error(values)) + self.motion.reverse_penalty(est, t_s)
                - float(np.sum(terms.path_loglik(est[:, :2], est[:, 2]))))

    def track(self, measurements: Measurements) -> Trajectory:
        n = len(measurements)
        terms = self.model.prepare(measurements)
        starts, pf = self.start(measurements, terms)
        if n == 0:
            return Trajectory(measurements.names, measurements.t_s.copy(), pf.pos_m, pf.heading_rad, pf.cov,
                              source=f"{measurements.source}/smoother-{self.config_hash}", extra=self._extra())
        sc = self.cfg.smoother
        # several starts: a few rounds each, then the one with the lowest negative log posterior goes on
        first = sc.sequence_select_rounds if len(starts) > 1 else sc.iterations
        fac = self.factors(measurements, terms)
        fac.speeds_from(starts["pf"])  # speed_mean: the PF trajectory's local speeds, for every start
        runs = {name: _Rounds(self, measurements, terms, init, fac) for name, init in starts.items()}
        dropped: dict[str, int] = {}
        early = sc.sequence_early_drop and len(runs) > 1 and first > 1
        last = {name: it.result().objective for name, it in runs.items()} if early else {}  # at the starts
        for k in range(1, first + 1):
            for name, it in runs.items():
                if name not in dropped:
                    it.step()
            alive = [name for name in runs if name not in dropped]
            if early and k < first and len(alive) > 1:
                obj = {name: runs[name].result().objective for name in alive}
                best = min(obj.values())
                for name in alive:
                    # the objective cannot catch up by the last selection round if it kept falling at its
                    # last round's rate (rounds converge: their gains shrink), with a margin (nats) to spare
                    gain = max(last[name] - obj[name], 0.0)
                    if obj[name] - best > sc.sequence_drop_margin + (first - k) * gain:
                        dropped[name] = k
                last.update(obj)
        results = {name: it.result() for name, it in runs.items()}
        start = min((name for name in runs if name not in dropped), key=lambda name: results[name].objective)
        r = results[start]
        if not r.converged and r.rounds < sc.iterations:
            more = self.smooth(measurements, terms, r.est, sc.iterations - r.rounds, fac,
                               velocities_of(r.values, n) if fac.wnoa else None)
            r = replace(more, rounds=r.rounds + more.rounds)
        cov = self.covariances(r)
        if cov is None:
            cov = pf.cov
        return Trajectory(measurements.names, np.asarray(measurements.t_s, float).copy(), r.est[:, :2].copy(),
                          r.est[:, 2].copy(), cov, source=f"{measurements.source}/smoother-{self.config_hash}",
                          extra=self._extra(candidate=r.chosen, rounds=r.rounds, start=start,
                                            objectives={k: v.objective for k, v in results.items()},
                                            dropped_after_round=dropped,
                                            objective=r.objective,
                                            pf_pos_m=pf.pos_m, pf_heading_rad=pf.heading_rad))
