"""The smoother's factor graph (:mod:`carttrack.trackers.smoother`): the gtsam factors
of one sequence (:class:`_Factors`: the motion model's between or constant-velocity
factors, the odometry factors, the robust unaries of the candidates), the elimination
ordering of a chain of any length, the optimizer's parameters, and conversions between
gtsam values and pose arrays. Split out of ``smoother.py``; the code is the same."""
from __future__ import annotations

import functools
import math

import gtsam
import numpy as np

from ..angles import wrap_rad
from ..config import SmootherConfig
from .common import frame_dt
from .measurement_models import FrameTerms
from .motion import CartMotionModel, OdometryStep

WEAK_PRIOR_SIGMA = np.array([30.0, 30.0, math.pi])  # keeps frames without any unary factor well-posed
# Longest chain eliminated in frame order. gtsam's elimination tree, Bayes tree and their
# destructors recurse once per tree level: frame order makes a chain of N frames N levels
# deep, and ~90,000 frames overflow an 8 MB stack (a segfault). Longer sequences use the
# nested-dissection order of :func:`elimination_ordering` (log2 N levels, same solution).
CHAIN_ORDER_MAX_FRAMES = 10_000
FUSION_BLOCK = 4096  # frames per block of _Factors.cov_fusion (~3 MB of (frames, K, 3, 3) arrays at K = 10)


def velocity_key(i: int) -> int:
    """gtsam key of frame i's velocity state (``smoother.motion_prior = "wnoa"``); frame
    i's pose has the key i."""
    return int(gtsam.symbol("v", int(i)))


def elimination_ordering(n: int, chain_max: int | None = None, velocities: bool = False) -> gtsam.Ordering:
    """Elimination order of a chain of ``n`` poses: frame order up to ``chain_max``
    (default :data:`CHAIN_ORDER_MAX_FRAMES`; no fill-in, the fastest), else nested
    dissection: frames sorted by the number of trailing zero bits of ``i + 1`` (every
    other frame first, then every fourth, ...), an elimination tree ``log2(n)`` deep:
    bounded stack on any length, at about 1.5 times the solve time of frame order.
    ``velocities``: each frame's velocity state (:func:`velocity_key`) right after its pose."""
    return _ordering(int(n), n <= (CHAIN_ORDER_MAX_FRAMES if chain_max is None else chain_max), bool(velocities))


@functools.lru_cache(maxsize=4)
def _ordering(n: int, frame_order: bool, velocities: bool = False) -> gtsam.Ordering:
    if frame_order:
        frames = range(n)
    else:
        x = np.arange(1, n + 1)
        level = np.log2(x & -x).astype(int)  # trailing zero bits of i + 1
        frames = [int(i) for i in np.argsort(level, kind="stable")]
    if not velocities:
        return gtsam.Ordering(list(frames))
    return gtsam.Ordering([k for i in frames for k in (i, velocity_key(i))])


def optimizer_params(sc, ordering: gtsam.Ordering):
    """The gtsam optimizer class of one association round (``smoother.optimizer``) and
    its parameters: at most ``smoother.max_lm_iterations`` iterations, relative error
    tolerance ``smoother.optimizer_relative_tol`` (default 1e-4), absolute 1e-4, the
    given elimination ``ordering`` (a chain: no fill-in, no COLAMD per solve). The
    defaults (``lm``, 1e-4) are the smoother before this option (main at 0459487), step
    for step. EM re-linearises every round, so a round need not converge: on the speed
    sequence the tolerance 1e-3 takes dogleg from 71 to 59 iterations, 1.2-1.35x faster
    than ``lm``, within the accuracy rule of ``evaluation/results_tracker_speed.md``
    before the metric odometry step; with that step (the default since) dogleg at 1e-3
    costs video 4 without verification 0.311 -> 0.327 m and 3.5 -> 4.2 deg, outside the
    rule, so it is not the default.

    ``dogleg``: Powell's dogleg, gtsam's default trust region (initial radius
    1). Each iteration linearises and eliminates once; a rejected step only shrinks the
    radius and re-evaluates the error. ``lm`` (default): Levenberg-Marquardt with gtsam's defaults
    (lambda 1e-5, factor 10), where each rejected step re-eliminates the damped system:
    on the 4,973-frame speed sequence 152 eliminations in 61 iterations (91 rejected
    steps) against dogleg's 71 (``evaluation/results_tracker_speed.md``)."""
    if sc.optimizer == "dogleg":
        cls, params = gtsam.DoglegOptimizer, gtsam.DoglegParams()
    elif sc.optimizer == "lm":
        cls, params = gtsam.LevenbergMarquardtOptimizer, gtsam.LevenbergMarquardtParams()
    else:
        raise ValueError(f"smoother.optimizer = {sc.optimizer!r}: expected 'dogleg' or 'lm'")
    params.setMaxIterations(sc.max_lm_iterations)
    params.setRelativeErrorTol(float(sc.optimizer_relative_tol))
    params.setAbsoluteErrorTol(1e-4)
    params.setOrdering(ordering)
    return cls, params


def _rot3(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def local_to_global_cov(cov_local: np.ndarray, theta) -> np.ndarray:
    """gtsam's Pose2 covariance (tangent space at the pose: x, y in the pose's frame)
    to (x, y, heading) in the world frame; (3, 3) and a float, or (N, 3, 3) and (N,)."""
    th = np.asarray(theta, float)
    c, s = np.cos(th), np.sin(th)
    r = np.zeros(th.shape + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1], r[..., 2, 2] = c, -s, s, c, 1.0
    return r @ cov_local @ np.swapaxes(r, -1, -2)


@functools.lru_cache(maxsize=16)
def _m_estimator(kind: str, k: float):
    return {"cauchy": gtsam.noiseModel.mEstimator.Cauchy, "huber": gtsam.noiseModel.mEstimator.Huber,
            "tukey": gtsam.noiseModel.mEstimator.Tukey}[kind].Create(k)


def _robust(cfg, base):
    kind, k = cfg.smoother.robust, cfg.smoother.robust_k
    if kind == "none":
        return base
    return gtsam.noiseModel.Robust.Create(_m_estimator(kind, float(k)), base)


class _Factors:
    """Builds the graph's factors for one sequence: the motion model's factors (per step a
    blind between factor, or with ``smoother.motion_prior = "wnoa"`` a constant-velocity
    factor), the odometry factors (where the sequence has odometry) and the unaries.

    Constant velocity (``wnoa``): each frame i has a velocity state (:func:`velocity_key`):
    the body-frame twist (forward m/s, sideways m/s, turn rate rad/s); consecutive frames
    whose step is coherent (``0 < dt <= motion.coherence_s``) are linked by gtsam's
    white-noise-on-acceleration prior (``gtsam.WnoaMotionFactorPose2``, power spectral
    density ``cv_accel_sigma_mps2^2`` forward and sideways, ``cv_yaw_accel_sigma_radps2^2``
    for the turn rate): the pose moves by the (interpolated) velocity and the velocity
    persists, so a frame without any candidate keeps the speed of the frames around it
    and the ends are not pulled inward. Each frame's velocity has a prior on its sideways
    speed: 0 with std ``cv_lateral_speed_sigma_mps`` (a cart rolls along its heading, on
    arcs: then the twist's sideways part is 0); a frame that no coherent step links to a
    neighbour (between two gaps) has nothing else on its velocity and gets the weak prior
    ``cv_speed_sigma_mps`` (m/s, rad/s) on its forward speed and turn rate too (on every
    frame that prior would shrink the speed of the whole track: 0.14 m at the ends of a
    noise-free straight track at 0.9 m/s with std 2). A step that is not coherent (a gap, or a repeated time stamp) gets the
    blind between factor's gap model instead, and the velocities on its two sides are
    not linked."""

    def __init__(self, cfg: SmootherConfig, terms: FrameTerms, t_s: np.ndarray, motion: CartMotionModel | None = None,
                 steps: list[OdometryStep | None] | None = None):
        self.cfg = cfg
        self.terms = terms
        self.t_s = np.asarray(t_s, float)
        self.dts = frame_dt(t_s)
        mh = math.radians(cfg.smoother.min_heading_sigma_deg)
        self.motion = motion if motion is not None else CartMotionModel(cfg.motion, mh)
        self.steps = steps if steps is not None else [None] * len(self.dts)
        self._iso_sig = None
        if terms.inv_cov is None:
            self._iso_sig = np.sqrt([1 / terms.inv_sp2, 1 / terms.inv_sp2, 1 / terms.inv_sh2])
        self._between_cache: dict[float, object] = {}
        self._mh = mh
        self._weak = gtsam.noiseModel.Diagonal.Sigmas(WEAK_PRIOR_SIGMA)
        self._odom_kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(float(cfg.motion.odometry_robust_k))
        sc = cfg.smoother
        self.wnoa = sc.motion_prior == "wnoa"
        if self.wnoa:
            a, w = float(sc.cv_accel_sigma_mps2), float(sc.cv_yaw_accel_sigma_radps2)
            self._qc = np.array([a * a, a * a, w * w])
            lat_info = 1.0 / float(sc.cv_lateral_speed_sigma_mps) ** 2
            self._lateral_prior = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, lat_info, 0.0]))
            self._vel_prior = gtsam.noiseModel.Diagonal.Sigmas(
                np.array([sc.cv_speed_sigma_mps, sc.cv_lateral_speed_sigma_mps, sc.cv_speed_sigma_mps], float))
            self.coherent = (self.dts > 0) & (self.dts <= cfg.motion.coherence_s)
            self.coherent[:1] = False

    def cv_factors(self) -> list:
        """The constant-velocity part of the motion graph (``wnoa``): per frame the velocity
        prior (sideways only where a coherent step links the frame), per coherent step the
        WNOA factor (built once: it does not depend on the estimate)."""
        got = self.__dict__.get("_cv")
        if got is None:
            zero = np.zeros(3)
            linked = self.coherent | np.r_[self.coherent[1:], False]
            got = [gtsam.PriorFactorVector(velocity_key(i), zero, self._lateral_prior if linked[i] else self._vel_prior)
                   for i in range(len(self.dts))]
            for i in np.nonzero(self.coherent)[0].tolist():
                got.append(gtsam.WnoaMotionFactorPose2(
                    gtsam.StateData(i - 1, velocity_key(i - 1), float(self.t_s[i - 1])),
                    gtsam.StateData(i, velocity_key(i), float(self.t_s[i - 1] + self.dts[i])), self._qc))
            self._cv = got
        return got

    def velocities(self, poses: np.ndarray) -> np.ndarray:
        """A start for the velocity states (``wnoa``) from poses (N, 3): per frame the mean
        body-frame twist (forward, sideways, turn rate) of its coherent steps in and out
        (each ``relative_pose / dt``); 0 for a frame without one."""
        n = len(poses)
        out = np.zeros((n, 3))
        if n < 2:
            return out
        a, b = poses[:-1], poses[1:]
        c, s_ = np.cos(a[:, 2]), np.sin(a[:, 2])
        d = b[:, :2] - a[:, :2]
        dt = np.where(self.coherent[1:], self.dts[1:], 1.0)
        tw = np.column_stack([c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1],
                              wrap_rad(b[:, 2] - a[:, 2])]) / dt[:, None]
        ok = self.coherent[1:].astype(float)[:, None]
        num, cnt = np.zeros((n, 3)), np.zeros((n, 1))
        num[1:] += tw * ok
        cnt[1:] += ok
        num[:-1] += tw * ok
        cnt[:-1] += ok
        return np.where(cnt > 0, num / np.maximum(cnt, 1.0), 0.0)

    def values(self, poses: np.ndarray, velocities: np.ndarray | None = None) -> gtsam.Values:
        """``poses`` (N, 3) as gtsam Values, with the velocity states (``wnoa``: the given
        ones, else :meth:`velocities` of the poses)."""
        v = _values(poses)
        if self.wnoa:
            vel = self.velocities(poses) if velocities is None else velocities
            for i, x in enumerate(np.asarray(vel, float)):
                v.insert(velocity_key(i), x)
        return v

    @property
    def has_odometry(self) -> bool:
        return any(s is not None for s in self.steps)

    def between(self, i: int, speed_mps: float = 0.0):
        """The motion model's factor between frame i-1 and i (mean: ``speed_mps`` ahead)."""
        dt = round(float(self.dts[i]), 3)
        nm = self._between_cache.get(dt)
        if nm is None:
            nm = gtsam.noiseModel.Diagonal.Sigmas(self.motion.between_sigmas(dt))
            self._between_cache[dt] = nm
        if speed_mps == 0.0:
            return gtsam.BetweenFactorPose2(i - 1, i, gtsam.Pose2(0.0, 0.0, 0.0), nm)
        m = self.motion.between_mean(float(self.dts[i]), speed_mps)
        return gtsam.BetweenFactorPose2(i - 1, i, gtsam.Pose2(float(m[0]), float(m[1]), float(m[2])), nm)

    def odometry(self, i: int, speed_mps: float = 0.0):
        """The odometry factor between frame i-1 and i under a Cauchy kernel
        (``motion.odometry_robust_k``), or None where step i has no odometry."""
        got = self.motion.odometry_between(float(self.dts[i]), self.steps[i], speed_mps)
        if got is None:
            return None
        mean, cov = got
        nm = gtsam.noiseModel.Robust.Create(self._odom_kernel, gtsam.noiseModel.Gaussian.Covariance(cov))
        return gtsam.BetweenFactorPose2(i - 1, i, gtsam.Pose2(float(mean[0]), float(mean[1]), float(mean[2])), nm)

    fixed_speeds: np.ndarray | None = None  # set by :meth:`speeds_from`: the same for every start and round

    def speeds_from(self, est: np.ndarray) -> None:
        """Fix the between factors' speeds to the local speeds of ``est`` (the particle
        filter's trajectory): every start and every round then optimises the same
        motion factors, and their objectives compare (a start's own speeds would let a
        jumpy start absorb its jumps)."""
        if self.cfg.smoother.speed_mean:
            self.fixed_speeds = self.motion.local_speeds(est, self.t_s, self.cfg.smoother.speed_window_s)

    def speeds(self, est: np.ndarray | None) -> np.ndarray:
        """Per step the forward speed of the between factors' mean (N,): 0 (the zero-mean
        factor) unless ``smoother.speed_mean``, then the fixed speeds of
        :meth:`speeds_from`, else the local speed of ``est``
        (:meth:`CartMotionModel.local_speeds`)."""
        if not self.cfg.smoother.speed_mean:
            return np.zeros(len(self.dts))
        if self.fixed_speeds is not None:
            return self.fixed_speeds
        if est is None:
            return np.zeros(len(self.dts))
        return self.motion.local_speeds(est, self.t_s, self.cfg.smoother.speed_window_s)

    def consistent(self, i: int, est: np.ndarray) -> bool:
        """Whether odometry step i agrees with the estimate ``est`` (N, 3) (the gate; with
        ``motion.odometry_gate_sigmas = 0`` every step does, without computing its relative pose)."""
        if self.motion.cfg.odometry_gate_sigmas <= 0:
            return True
        return self.motion.odometry_consistent(self.steps[i], relative_pose(est[i - 1], est[i]))

    def unary(self, i: int, k: int):
        t = self.terms
        c = t.pos_m[i, k]
        h = float(t.heading_rad[i, k])
        if self._iso_sig is not None:
            nm = _robust(self.cfg, gtsam.noiseModel.Diagonal.Sigmas(self._iso_sig / math.sqrt(t.power[i])))
        else:  # the candidate's covariance, in the tangent space at the candidate pose
            r = _rot3(h)
            nm = _robust(self.cfg, gtsam.noiseModel.Gaussian.Covariance(r.T @ t.component_cov(i, k) @ r / t.power[i]))
        return gtsam.PriorFactorPose2(i, gtsam.Pose2(float(c[0]), float(c[1]), h), nm)

    def em_unaries(self, est: np.ndarray, min_resp: float) -> dict:
        """EM association: per frame one factor equal (up to a constant) to the
        responsibility-weighted sum of the candidates' Gaussian factors at the
        current estimate ``est`` (N, 3); frames whose inlier responsibility is below
        ``min_resp`` get none."""
        t = self.terms
        rf, ru, _ = t.responsibilities(est[:, :2], est[:, 2])
        rp = rf + ru
        out = {}
        p = t.power
        if t.isotropic:
            Rp = rp.sum(1)
            Rf = rf.sum(1)
            mp = np.einsum("nk,nkd->nd", rp, t.pos_m) / np.maximum(Rp, 1e-12)[:, None]
            off = wrap_rad(t.heading_rad - est[:, 2, None])
            mh = wrap_rad(est[:, 2] + np.sum(rf * off, 1) / np.maximum(Rf, 1e-12))
            sp = 1.0 / math.sqrt(t.inv_sp2)
            sh = 1.0 / math.sqrt(t.inv_sh2)
            idx = np.nonzero(Rp >= min_resp)[0]
            sig = np.empty((len(idx), 3))
            sig[:, 0] = sp / np.sqrt(p[idx] * Rp[idx])
            sig[:, 1] = sig[:, 0]
            with np.errstate(divide="ignore"):
                sig[:, 2] = np.where(Rf[idx] > 1e-4, np.minimum(sh / np.sqrt(p[idx] * Rf[idx]), 10.0), 10.0)
            pose = np.column_stack([mp[idx], mh[idx]]).tolist()
            # _robust's kernel looked up once (the same shared m-estimator object), not per factor
            kind = self.cfg.smoother.robust
            kernel = None if kind == "none" else _m_estimator(kind, float(self.cfg.smoother.robust_k))
            diag, robust, prior, pose2 = (gtsam.noiseModel.Diagonal.Sigmas, gtsam.noiseModel.Robust.Create,
                                          gtsam.PriorFactorPose2, gtsam.Pose2)
            for j, i in enumerate(idx.tolist()):
                nm = diag(sig[j])
                if kernel is not None:
                    nm = robust(kernel, nm)
                out[i] = prior(i, pose2(*pose[j]), nm)
            return out
        return self._em_unaries_cov(est, rp, min_resp)

    def _em_unaries_cov(self, est: np.ndarray, rp: np.ndarray, min_resp: float) -> dict:
        """:meth:`em_unaries` where each candidate has its own covariance: the factors of
        :meth:`cov_fusion`, under the robust kernel; only the gtsam objects are made per frame."""
        idx, pose, cov = self.cov_fusion(est, rp, min_resp)
        kind = self.cfg.smoother.robust
        kernel = None if kind == "none" else _m_estimator(kind, float(self.cfg.smoother.robust_k))
        gauss, robust, prior, pose2 = (gtsam.noiseModel.Gaussian.Covariance, gtsam.noiseModel.Robust.Create,
                                       gtsam.PriorFactorPose2, gtsam.Pose2)
        out = {}
        for j, (i, xyh) in enumerate(zip(idx.tolist(), pose.tolist())):
            nm = gauss(cov[j])
            if kernel is not None:
                nm = robust(kernel, nm)
            out[i] = prior(i, pose2(*xyh), nm)
        return out

    def cov_fusion(self, est: np.ndarray, rp: np.ndarray, min_resp: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The EM factors' arithmetic where each candidate has its own covariance: for
        each frame whose responsibilities ``rp`` (N, K) sum to at least ``min_resp``, the
        information-weighted fusion of its candidates with responsibility above 1e-6,
        ``info = sum_k r_k p Lambda_k``, ``mean = info^-1 sum_k r_k p Lambda_k c_k`` (the
        candidates' headings unwrapped around the estimate ``est``), and its covariance
        ``info^-1`` rotated into the tangent space at the mean (symmetrised). Returns the
        frames (M,), their poses (M, 3; heading wrapped) and covariances (M, 3, 3).
        The frames go through in blocks of :data:`FUSION_BLOCK` (bounded memory on any
        length), each block's frames at once over (frames, K) arrays (an unused candidate
        contributes exact zeros): the values of the per-frame loop it replaced to float
        rounding (test: ``test_cov_fusion_equals_the_per_frame_loop``; bit for bit on the real
        data), at 0.26 s instead of 3.8 s for the rounds of ``run 4`` (cProfile,
        ``evaluation/results_tracker_speed.md``)."""
        idx = np.nonzero(rp.sum(1) >= min_resp)[0]
        if len(idx) == 0:
            return idx, np.zeros((0, 3)), np.zeros((0, 3, 3))
        parts = [self._fuse(est, rp, idx[s:s + FUSION_BLOCK]) for s in range(0, len(idx), FUSION_BLOCK)]
        return idx, np.concatenate([q for q, _ in parts]), np.concatenate([c for _, c in parts])

    def _fuse(self, est: np.ndarray, rp: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`cov_fusion` of the frames ``idx`` (poses, covariances)."""
        t, p = self.terms, self.terms.power
        r = rp[idx]                                                      # (M, K)
        use = r > 1e-6
        e2 = est[idx, 2, None]
        c = np.empty(r.shape + (3,))
        c[..., :2] = t.pos_m[idx]
        c[..., 2] = e2 + wrap_rad(t.heading_rad[idx] - e2)
        lam = (r[..., None, None] * t.inv_cov[idx]) * p[idx, None, None, None]  # (M, K, 3, 3)
        lam = np.where(use[..., None, None], lam, 0.0)                   # an unused candidate may be padding
        c = np.where(use[..., None], c, 0.0)
        info = lam.sum(1)
        mean = np.linalg.solve(info, np.einsum("mkij,mkj->mi", lam, c)[..., None])[..., 0]
        cs, sn = np.cos(mean[:, 2]), np.sin(mean[:, 2])
        rot = np.zeros((len(idx), 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = cs, -sn, sn, cs, 1.0
        cov = np.swapaxes(rot, 1, 2) @ np.linalg.inv(info) @ rot
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        return np.column_stack([mean[:, :2], wrap_rad(mean[:, 2])]), cov

    def motion_graph(self, est: np.ndarray | None = None, gate: bool = True) -> gtsam.NonlinearFactorGraph:
        """The between factors of the whole sequence (means from ``est``'s local speeds
        with ``smoother.speed_mean``) and its odometry factors (those that pass the gate
        at ``est`` when ``gate``; all of them without an estimate or gate). The factors
        are built once per set of speeds (:meth:`_motion_factors`: the fixed speeds of
        :meth:`speeds_from` give one set for every start and round), and the graph itself
        where it does not depend on ``est``: without odometry, without ``gate`` or with the
        gate off (``motion.odometry_gate_sigmas = 0``, the default)."""
        speeds = self.speeds(est)
        between, odometry = self._motion_factors(speeds)
        # the gate at ``est`` selects odometry factors only where there are some and the gate is on
        # (``motion.odometry_gate_sigmas > 0``; off, every step passes it): otherwise the graph does
        # not depend on ``est`` and is built once per set of factors
        gated = gate and est is not None and self.has_odometry and self.motion.cfg.odometry_gate_sigmas > 0
        if not gated:
            g = self.__dict__.get("_motion")
            if g is not None and g[0] is between:
                return g[1]
        g = gtsam.NonlinearFactorGraph()
        if self.wnoa:
            for f in self.cv_factors():
                g.add(f)
        for i in range(1, len(self.dts)):
            if not (self.wnoa and self.coherent[i]):
                g.add(between[i - 1])
            if self.steps[i] is not None and (not gated or self.consistent(i, est)):
                f = odometry[i]
                if f is not None:
                    g.add(f)
        if not gated:
            self._motion = (between, g)
        return g

    def _motion_factors(self, speeds: np.ndarray) -> tuple[list, dict]:
        """The between factors (step 1 .. N-1) and the odometry factors by step (None where
        a step has nothing) for these speeds; the last set is kept (gtsam factors are
        immutable and shared by the graphs that hold them)."""
        got = self.__dict__.get("_motion_factor_set")
        if got is not None and np.array_equal(got[0], speeds):
            return got[1], got[2]
        between = [self.between(i, float(speeds[i])) for i in range(1, len(self.dts))]
        odometry = {i: self.odometry(i, float(speeds[i])) for i in range(1, len(self.dts)) if self.steps[i] is not None}
        self._motion_factor_set = (np.array(speeds, copy=True), between, odometry)
        return between, odometry

    def weak(self, i: int, pose: np.ndarray):
        return gtsam.PriorFactorPose2(i, gtsam.Pose2(float(pose[0]), float(pose[1]), float(pose[2])), self._weak)


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose b (3,) in the frame of pose a (3,): (forward, lateral, heading change)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_rad(b[2] - a[2]))])


def _values(poses: np.ndarray) -> gtsam.Values:
    v = gtsam.Values()
    for i, p in enumerate(poses):
        v.insert(i, gtsam.Pose2(float(p[0]), float(p[1]), float(p[2])))
    return v


def velocities_of(values: gtsam.Values, n: int) -> np.ndarray:
    """The velocity states (N, 3) of frames 0..n-1 in ``values`` (``wnoa``)."""
    return np.array([values.atVector(velocity_key(i)) for i in range(n)], float).reshape(n, 3)


def _poses(values: gtsam.Values, n: int) -> np.ndarray:
    out = np.asarray(gtsam.utilities.extractPose2(values), float)  # (n, 3), in key order 0..n-1
    if out.shape != (n, 3):
        raise RuntimeError(f"expected {n} Pose2 values, got {out.shape}")
    return out
