"""The fixed-lag smoother (tracker ``fixedlag``): the smoother's factors (:mod:`.smoother`),
solved online by gtsam's fixed-lag smoothers; each frame is output when it leaves the
``fixedlag.lag_s`` window, from the causal particle filter's start and association."""
from __future__ import annotations

import gtsam
import numpy as np

from ..config import SmootherConfig
from ..errors import ConfigError
from ..measurement import Measurements, Trajectory
from .common import ensure_psd
from .factor_graph import local_to_global_cov
from .smoother import SmootherTracker, cleaned


class FixedLagSmootherTracker(SmootherTracker):
    name = "fixedlag"

    def __init__(self, cfg: SmootherConfig, *args, **kwargs):
        if cfg.smoother.motion_prior != "between":
            raise ConfigError(f"fixedlag: smoother.motion_prior = {cfg.smoother.motion_prior!r} is not supported by "
                              "the fixed-lag smoother (only 'between'); use the tracker 'smoother' for it")
        super().__init__(cfg, *args, **kwargs)

    def track(self, measurements: Measurements) -> Trajectory:
        n = len(measurements)
        fl = self.cfg.fixedlag
        terms = self.model.prepare(measurements)
        pf = self.pf.run(cleaned(measurements, self.pf.motion), terms)
        src = f"{measurements.source}/fixedlag-{self.config_hash}"
        if n == 0:
            return Trajectory(measurements.names, measurements.t_s.copy(), pf.pos_m, pf.heading_rad, pf.cov,
                              source=src, extra=self._extra())
        t_s = np.asarray(measurements.t_s, float)
        init = np.column_stack([pf.pos_m, pf.heading_rad])
        k, inlier = terms.best_component(init[:, :2], init[:, 2])
        chosen = np.where(inlier, k, -1)
        fac = self.factors(measurements, terms)
        # the between factors' speed: the causal PF's speed state (smoother.speed_mean)
        speeds = pf.speed_mps if self.cfg.smoother.speed_mean else np.zeros(n)
        if self.cfg.smoother.association == "em":  # each frame's factor from the causal PF estimate
            unary = fac.em_unaries(init, self.cfg.smoother.min_responsibility)
        else:
            unary = {int(i): fac.unary(int(i), int(chosen[i])) for i in np.nonzero(chosen >= 0)[0]}
        if fl.method == "batch":
            smoother = gtsam.BatchFixedLagSmoother(fl.lag_s)
        else:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(0.01)
            smoother = gtsam.IncrementalFixedLagSmoother(fl.lag_s, params)
        est = init.copy()
        cov = np.empty((n, 3, 3))
        done = 0  # frames [0, done) have their output
        latest = None

        def marginal_cov(keys):
            if fl.method != "batch":
                return [smoother.marginalCovariance(j) for j in keys]
            # BatchFixedLagSmoother has no marginalCovariance in the Python wrapper: the window's graph
            fs = smoother.getFactors()
            g = gtsam.NonlinearFactorGraph()
            for k in range(fs.size()):
                f = fs.at(k)
                if f is not None:
                    g.add(f)
            m = gtsam.Marginals(g, latest)
            return [m.marginalCovariance(j) for j in keys]

        def emit(upto: int):
            nonlocal done
            keys = list(range(done, upto))
            for j, c in zip(keys, marginal_cov(keys)):
                p = latest.atPose2(j)
                est[j] = (p.x(), p.y(), p.theta())
                cov[j] = local_to_global_cov(c, est[j, 2])
            done = upto

        for i in range(n):
            # frames older than t_i - lag leave the window in this update: output them first
            if latest is not None:
                upto = int(np.searchsorted(t_s, t_s[i] - fl.lag_s, side="left"))
                if upto > done:
                    emit(upto)
            graph = gtsam.NonlinearFactorGraph()
            if i == 0:
                graph.add(fac.weak(0, init[0]))
            else:
                graph.add(fac.between(i, float(speeds[i])))
                # odometry where it agrees with the causal PF's estimate of frames i-1 and i (the gate)
                if fac.steps[i] is not None and fac.consistent(i, init):
                    f = fac.odometry(i, float(speeds[i]))
                    if f is not None:
                        graph.add(f)
            if i in unary:
                graph.add(unary[i])
            vals = gtsam.Values()
            # start from the smoother's previous pose moved to the PF's estimate of this frame
            vals.insert(i, gtsam.Pose2(float(init[i, 0]), float(init[i, 1]), float(init[i, 2])))
            stamps = {i: float(t_s[i])}
            smoother.update(graph, vals, stamps)
            latest = smoother.calculateEstimate()
        emit(n)
        return Trajectory(measurements.names, t_s.copy(), est[:, :2].copy(), est[:, 2].copy(), ensure_psd(cov),
                          source=src, extra=self._extra(candidate=chosen, lag_s=fl.lag_s, pf_pos_m=pf.pos_m,
                                                        pf_heading_rad=pf.heading_rad))
