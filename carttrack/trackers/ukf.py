"""Unscented Kalman filter: the unimodal baseline.

filterpy's ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` over the state
``(x, y, heading, v)`` (motion: :func:`carttrack.trackers.motion.ukf_fx`, process
noise growing with the elapsed time). Heading residuals and means are wrapped with
:mod:`carttrack.angles` (``residual_x``, ``residual_z``, ``x_mean_fn``,
``z_mean_fn``).

Each frame: predict over the real dt, then gate the candidates: the candidate with
the smallest Mahalanobis distance ``y' S^-1 y`` to the predicted measurement (``S``
from the unscented transform plus the candidate's noise) is used if it is inside the
chi-square gate ``ukf.gate_chi2``; when none is, the frame is predict-only. After
``ukf.reset_after_s`` seconds without a gated measurement the filter re-initialises
at the top-1 candidate of the first frame whose inlier probability (the calibrated
``pi_in`` of :mod:`carttrack.trackers.measurement_models`) is at least
``ukf.reset_min_inlier_prob`` (the only recovery a unimodal filter has; re-initialising
on a frame whose candidates are a guess, e.g. while the retrieval fails at the end of
video 0, put the filter 14-19 m off until the next reset).
Measurement noise: the calibrated inlier sigmas (retrieval) or the candidate's own
covariance times the calibrated ``cov_scale``.

Odometry (``Measurements.odometry``) enters the prediction
(:meth:`CartMotionModel.ukf_fx`, :meth:`CartMotionModel.ukf_process_cov`). Failure
detection: when no candidate passes the gate after the odometry prediction, the frame is
predicted again with the blind model from the same state; if a candidate passes then,
the odometry step is taken for a failure and the blind prediction is kept.
"""
from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

from ..angles import wrap_rad
from ..config import UKFConfig, config_hash
from ..measurement import Measurements, Trajectory
from .common import ensure_psd, frame_dt
from .measurement_models import MeasurementModel
from .motion import CartMotionModel


def residual_x(a, b):
    y = np.subtract(a, b)
    y[2] = wrap_rad(y[2])
    return y


def residual_z(a, b):
    y = np.subtract(a, b)
    y[2] = wrap_rad(y[2])
    return y


def _angle_mean(angles, wm):
    """Weighted mean of sigma-point angles: linear in wrapped offsets from the first
    (central) point, so negative sigma-point weights cannot flip it (as a plain
    circular mean of sin/cos could); for positive weights it agrees with
    circular_mean_rad to first order."""
    ref = angles[0]
    return wrap_rad(ref + np.dot(wm, wrap_rad(angles - ref)))


def state_mean(sigmas, wm):
    x = np.dot(wm, sigmas)
    x[2] = _angle_mean(sigmas[:, 2], wm)
    return x


def z_mean(sigmas, wm):
    z = np.dot(wm, sigmas)
    z[2] = _angle_mean(sigmas[:, 2], wm)
    return z


def hx(x):
    return np.asarray(x[:3], float)


class UKFTracker:
    name = "ukf"

    def __init__(self, cfg: UKFConfig, model: MeasurementModel, seed: int = 0, motion: CartMotionModel | None = None):
        self.cfg = cfg
        self.model = model
        self.seed = int(seed)  # the UKF is deterministic; kept for the common interface
        self.config_hash = config_hash(cfg)
        self.motion = motion if motion is not None else CartMotionModel(cfg.motion)

    def _R(self, meas: Measurements, i: int, k: int) -> np.ndarray:
        if meas.cov is not None:
            return ensure_psd(meas.cov[i, k] * self.model.cov_scale)
        sp, sh = self.model.sigma_pos_m, self.model.sigma_heading_rad
        return np.diag([sp * sp, sp * sp, sh * sh])

    def _new_filter(self, meas: Measurements, i: int, k: int = 0) -> UnscentedKalmanFilter:
        u = self.cfg.ukf
        pts = MerweScaledSigmaPoints(4, alpha=u.alpha, beta=u.beta, kappa=u.kappa, subtract=residual_x)
        f = UnscentedKalmanFilter(dim_x=4, dim_z=3, dt=1.0, hx=hx, fx=self.motion.ukf_fx, points=pts,
                                  x_mean_fn=state_mean, z_mean_fn=z_mean, residual_x=residual_x,
                                  residual_z=residual_z)
        f.x = np.array([meas.pos_m[i, k, 0], meas.pos_m[i, k, 1], meas.heading_rad[i, k], 0.3])
        f.P = np.diag([u.init_sigma_m ** 2, u.init_sigma_m ** 2, math.radians(u.init_sigma_heading_deg) ** 2,
                       u.init_sigma_speed_mps ** 2])
        return f

    def _gate(self, meas: Measurements, i: int, sig_h: np.ndarray, f) -> tuple[int, float]:
        """The valid candidate with the smallest Mahalanobis distance inside the gate (-1: none)."""
        ks = np.nonzero(meas.valid[i])[0]
        z = np.column_stack([meas.pos_m[i, ks], meas.heading_rad[i, ks]])
        best, best_d2 = -1, self.cfg.ukf.gate_chi2
        if meas.cov is None:  # one noise for every candidate: one innovation covariance
            zp, S = unscented_transform(sig_h, f.Wm, f.Wc, self._R(meas, i, 0), z_mean, residual_z)
            y = z - zp
            y[:, 2] = wrap_rad(y[:, 2])
            try:
                d2 = np.einsum("ki,ki->k", y, np.linalg.solve(S, y.T).T)
            except np.linalg.LinAlgError:
                return -1, math.inf
            j = int(np.argmin(d2))
            return (int(ks[j]), float(d2[j])) if d2[j] < best_d2 else (-1, float(d2[j]))
        for j, k in enumerate(ks):
            zp, S = unscented_transform(sig_h, f.Wm, f.Wc, self._R(meas, i, k), z_mean, residual_z)
            y = residual_z(z[j], zp)
            try:
                d2 = float(y @ np.linalg.solve(S, y))
            except np.linalg.LinAlgError:
                continue
            if d2 < best_d2:
                best, best_d2 = int(k), d2
        return best, best_d2

    def track(self, measurements: Measurements) -> Trajectory:
        meas = measurements.top(min(self.model.top_k, measurements.k))
        n = len(meas)
        u = self.cfg.ukf
        pos = np.zeros((n, 2))
        head = np.zeros(n)
        cov = np.zeros((n, 3, 3))
        used = np.full(n, -1)
        dts = frame_dt(meas.t_s)
        steps = self.motion.steps(measurements.odometry, n)
        odom_used = np.zeros(n, bool)
        _, log_out = self.model.log_weights(meas)
        confident = -np.expm1(log_out) >= u.reset_min_inlier_prob  # pi_in = 1 - exp(log(1 - pi_in))
        f = None
        since = 0.0
        for i in range(n):
            if f is None:
                f = self._new_filter(meas, i)
                used[i] = 0
            else:
                dt = float(dts[i])
                step = steps[i]
                x0, p0 = (f.x.copy(), f.P.copy()) if step is not None else (None, None)
                f.Q = self.motion.ukf_process_cov(dt, step)
                f.predict(dt=dt, step=step)
                f.P = ensure_psd(f.P)
                sig_h = np.array([hx(s) for s in f.sigmas_f])
                best, best_d2 = self._gate(meas, i, sig_h, f)
                odom_used[i] = step is not None
                if step is not None and best < 0:  # failure detection: does the blind prediction gate?
                    x1, p1, s1 = f.x.copy(), f.P.copy(), f.sigmas_f.copy()
                    f.x, f.P = x0, p0
                    f.Q = self.motion.ukf_process_cov(dt, None)
                    f.predict(dt=dt)
                    f.P = ensure_psd(f.P)
                    sig_b = np.array([hx(s) for s in f.sigmas_f])
                    best_b, _ = self._gate(meas, i, sig_b, f)
                    if best_b >= 0:
                        best, odom_used[i] = best_b, False
                    else:  # neither gates: keep the odometry prediction
                        f.x, f.P, f.sigmas_f = x1, p1, s1
                if best >= 0:
                    z = np.array([meas.pos_m[i, best, 0], meas.pos_m[i, best, 1], meas.heading_rad[i, best]])
                    f.update(z, R=self._R(meas, i, best))
                    f.x[2] = wrap_rad(f.x[2])
                    f.P = ensure_psd(f.P)
                    used[i] = best
                    since = 0.0
                else:
                    since += dt
                    if since >= u.reset_after_s and confident[i]:
                        f = self._new_filter(meas, i)
                        used[i] = 0
                        since = 0.0
            pos[i] = f.x[:2]
            head[i] = wrap_rad(f.x[2])
            cov[i] = f.P[:3, :3]
        return Trajectory(meas.names, np.asarray(meas.t_s, float).copy(), pos, head, ensure_psd(cov),
                          source=f"{measurements.source}/ukf-{self.config_hash}",
                          extra={"tracker": "ukf", "config_hash": self.config_hash, "seed": self.seed,
                                 "measurement_model": self.model.params(), "calibration": self.model.info,
                                 "candidate": used, "odometry_used": odom_used})
