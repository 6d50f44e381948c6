"""Measurement likelihoods: the top-K candidates of a frame as a mixture plus an outlier floor.

For a state ``s = (x, y, heading)`` and a frame with candidates ``c_k`` (k = 0..K-1)::

    p(z | s) = pi_in * sum_k w_k N(s; c_k, Sigma_k) + (1 - pi_in) * f_floor

* ``w_k = softmax_k(score_k / temperature - rank_decay * k + inlier_gain * log(1 + n_k)
  + refined_logit * [k is a refined pose])`` over the valid candidates: a candidate's
  share of the inlier mass grows with its similarity and its essential-matrix inlier
  count ``n_k`` (geometric verification, ``Measurements.evidence``; 0 without it) and
  falls with its rank; a pose refined from several verified references' bearings
  (``evidence.refined``) gets a logit of its own;
* ``pi_in = max(sigmoid(inlier_logit + slopes . features), min_inlier_prob)``: the
  probability that some candidate is right, a logistic function of the frame's top
  similarity ``score_0``,
  its margin over the last candidate ``score_0 - score_{K-1}`` (a peaked top-K is a
  confident match; a flat one is a guess), and the trailing means of both over the
  last ``score_window`` frames (a stretch of weak matches is a failing stretch), and,
  for verified measurements, ``log(1 + max_k n_k)`` (a frame with a geometrically
  verified candidate is rarely wrong): see :func:`inlier_features`. The logistic is
  fitted on the reference videos; the lower
  bound (applied when tracking, not in the fit) keeps it from dismissing a query's
  right candidates outright where the query's conditions differ from every
  calibration pair's (e.g. a direction of travel only one reference video drove);
* ``Sigma_k``: ``diag(sigma_pos^2, sigma_pos^2, sigma_heading^2)`` for retrieval
  (Measurements.cov is None), or the localizer's own covariance times ``cov_scale``
  (a single pose with covariance, e.g. a regression localizer or an external file),
  with ``min_sigma_pos_m`` / ``min_sigma_heading_deg`` added in quadrature.
  For retrieval the heading term is von Mises (``kappa = 1 / sigma_heading^2``: the
  squared residual is the chord ``2 (1 - cos(dh))``, equal to ``dh^2`` for small
  residuals, periodic without any wrapping, and fast); with a covariance the heading
  residual is wrapped (carttrack.angles) and Gaussian;
* ``f_floor = 1 / (walkable area * 2 pi)``: the density of a pose anywhere in the
  store, so that one confident match in the wrong aisle costs the true track at most
  a bounded factor ``(1 - pi_in) f_floor / p(z | s)`` and cannot capture it.

Verified retrieval (``Measurements.evidence``, calibrated with evidence): the
candidates fall into three classes with scales of their own, ``Sigma_k =
diag(sigma_pos_c^2, sigma_pos_c^2, sigma_heading_c^2)`` for c = a pose refined from
bearings, a verified candidate (``sigma_pos_m``, ``sigma_heading_rad``) or an
unverified one (typically far wider in heading: a reference image that could not be
matched says little about the direction the query faces), all Gaussian in the wrapped
heading residual (the covariance path of :class:`FrameTerms`).

For retrieval the heading has a heavy tail of its own: ``N(heading)`` above is
``(1 - heading_outlier_prob) vonMises + heading_outlier_prob / (2 pi)``, because a
reference can be in the right place yet face another way (no reference passed
there with the query's heading).

With the floor every single-pose measurement has a heavy (Gaussian + uniform) tail.
All scales are fitted from the reference data by
:func:`carttrack.trackers.calibration.fit_measurement_model`; the config values are
the defaults when there is no calibration data. Every frame's log-likelihood is
multiplied by ``likelihood_power`` (< 1 tempers it: the errors of consecutive frames
are correlated, so they are not independent evidence).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from ..angles import wrap_rad
from ..config import MeasurementConfig
from ..measurement import Measurements

LOG2PI = float(np.log(2 * np.pi))
SCORE_CENTRE = 0.9
COEF_BLOCK = 512  # frames whose likelihood coefficients FrameTerms.loglik prepares at once
MARGIN_CENTRE = 0.05
EVIDENCE_CENTRE = 3.0  # log(1 + inliers) of about 20 inliers
N_LOGIT_FEATURES = 2   # per-candidate logit features: log(1 + inliers), refined pose


def _trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(x)])
    n = np.arange(1, len(x) + 1)
    lo = np.maximum(n - max(int(window), 1), 0)
    return (c[n] - c[lo]) / (n - lo)


def candidate_logit_features(meas: Measurements) -> np.ndarray:
    """(N, K, 2) per-candidate features of the mixture weights' logits: ``log(1 + n_k)``
    of the inlier count and 1 for a refined pose (zeros without verification)."""
    out = np.zeros(meas.valid.shape + (N_LOGIT_FEATURES,))
    ev = meas.evidence
    if ev is not None and len(meas):
        out[..., 0] = np.log1p(np.maximum(ev.inliers, 0))
        out[:, 0, 1] = ev.refined
        out[~meas.valid] = 0.0
    return out


def candidate_classes(meas: Measurements) -> np.ndarray:
    """(N, K) int: 0 a pose refined from bearings (candidate 0 where ``evidence.refined``),
    1 a verified candidate, 2 any other (all 2 without evidence)."""
    c = np.full(meas.valid.shape, 2, np.int64)
    ev = meas.evidence
    if ev is not None and len(meas):
        c[ev.verified] = 1
        c[ev.refined, 0] = 0
    return c


def evidence_feature(meas: Measurements) -> np.ndarray:
    """(N,) ``log(1 + max_k n_k) - EVIDENCE_CENTRE`` over the valid candidates; 0 when the
    measurements carry no geometric evidence."""
    if meas.evidence is None or not len(meas):
        return np.zeros(len(meas))
    inl = np.where(meas.valid, meas.evidence.inliers, 0)
    return np.log1p(np.maximum(inl.max(axis=1), 0)) - EVIDENCE_CENTRE


def inlier_features(meas: Measurements, window: int) -> np.ndarray:
    """(N, 5) centred features of the inlier logistic: top score, margin (top minus
    last valid candidate), their causal means over the last ``window`` frames, and the
    geometric evidence (:func:`evidence_feature`)."""
    valid = meas.valid
    s = np.nan_to_num(np.where(valid, meas.score, 0.0), neginf=0.0, posinf=0.0)
    top = s[:, 0] if len(s) else np.zeros(0)
    last = np.take_along_axis(s, (valid.sum(1, keepdims=True) - 1).clip(0), axis=1)[:, 0] if len(s) else top
    margin = top - last
    return np.column_stack([top - SCORE_CENTRE, margin - MARGIN_CENTRE,
                            _trailing_mean(top, window) - SCORE_CENTRE,
                            _trailing_mean(margin, window) - MARGIN_CENTRE, evidence_feature(meas)])


def _log_softmax(logits: np.ndarray, valid: np.ndarray) -> np.ndarray:
    z = np.where(valid, logits, -np.inf)
    m = np.max(z, axis=-1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    e = np.exp(z - m)
    return z - m - np.log(np.sum(e, axis=-1, keepdims=True))


def _log_sigmoid(x):
    return -np.logaddexp(0.0, -np.asarray(x, float))


def novelty(meas: Measurements, window: int = 3) -> np.ndarray:
    """Share of each frame's valid candidates that are not among the previous
    ``window`` frames' candidates (the same reference pose, to 1e-6): 1 for a new
    view, 0 when a stopped cart keeps retrieving the same references, whose errors
    are then one piece of evidence, not many."""
    n = len(meas)
    out = np.ones(n)
    key = np.round(np.concatenate([meas.pos_m, meas.heading_rad[..., None]], axis=-1) * 1e6).astype(np.int64)
    recent: list[set] = []
    for i in range(n):
        cur = [tuple(key[i, k]) for k in np.nonzero(meas.valid[i])[0]]
        if recent:
            seen = set().union(*recent)
            out[i] = 1.0 - sum(c in seen for c in cur) / max(len(cur), 1)
        recent.append(set(cur))
        if len(recent) > window:
            recent.pop(0)
    return out


_CFG = MeasurementConfig()  # the defaults live in the config; the model's mirror them


@dataclass(frozen=True)
class MeasurementModel:
    """Parameters of the mixture likelihood (see the module doc). The defaults are
    :class:`~carttrack.config.MeasurementConfig`'s (one place); the fields the config
    lacks are set by the calibration (the per-class scales of verified candidates) or
    derived (``log_floor_density`` from the walkable area)."""

    sigma_pos_m: float = _CFG.sigma_pos_m
    sigma_heading_rad: float = float(np.radians(_CFG.sigma_heading_deg))
    temperature: float = _CFG.temperature
    rank_decay: float = _CFG.rank_decay
    inlier_logit: float = _CFG.inlier_logit
    inlier_logit_slope: float = _CFG.inlier_logit_slope
    inlier_margin_slope: float = _CFG.inlier_margin_slope
    inlier_window_slope: float = _CFG.inlier_window_slope
    inlier_window_margin_slope: float = _CFG.inlier_window_margin_slope
    inlier_evidence_slope: float = _CFG.inlier_evidence_slope
    inlier_gain: float = _CFG.inlier_gain
    refined_logit: float = _CFG.refined_logit
    score_window: int = _CFG.score_window
    heading_outlier_prob: float = _CFG.heading_outlier_prob
    cov_scale: float = _CFG.cov_scale
    log_floor_density: float = float(-np.log(600.0 * 2 * np.pi))
    power: float = _CFG.likelihood_power
    novelty_min: float = _CFG.novelty_min
    novelty_window: int = _CFG.novelty_window
    top_k: int = _CFG.top_k
    min_sigma_pos_m: float = _CFG.min_sigma_pos_m
    min_sigma_heading_rad: float = float(np.radians(_CFG.min_sigma_heading_deg))
    min_inlier_prob: float = _CFG.min_inlier_prob
    sigma_pos_refined_m: float = 0.2
    sigma_heading_refined_rad: float = float(np.radians(2.0))
    sigma_pos_unverified_m: float = _CFG.sigma_pos_m
    sigma_heading_unverified_rad: float = float(np.radians(_CFG.sigma_heading_deg))
    evidence_scales: bool = False  # per-class scales of verified measurements (set by the calibration)
    calibrated: bool = False
    info: dict = field(default_factory=dict, compare=False)

    @classmethod
    def from_config(cls, cfg: MeasurementConfig, area_m2: float) -> "MeasurementModel":
        """The model of a config, by name: every field the two share, the angles in
        radians, ``power = likelihood_power`` and the floor density of ``area_m2``."""
        shared = {f.name: getattr(cfg, f.name) for f in fields(cls) if f.name != "calibrated" and hasattr(cfg, f.name)}
        return cls(**shared, sigma_heading_rad=float(np.radians(cfg.sigma_heading_deg)),
                   min_sigma_heading_rad=float(np.radians(cfg.min_sigma_heading_deg)), power=cfg.likelihood_power,
                   log_floor_density=float(-np.log(max(area_m2, 1.0) * 2 * np.pi)))

    def params(self) -> dict:
        d = asdict(self)
        d.pop("info")
        return d

    def with_(self, **kw) -> "MeasurementModel":
        return replace(self, **kw)

    def log_weights(self, meas: Measurements) -> tuple[np.ndarray, np.ndarray]:
        """log(pi_in w_k) (N, K) (-inf where invalid) and log(1 - pi_in) (N,)."""
        valid = meas.valid
        rank = np.arange(meas.k)[None, :]
        s = np.nan_to_num(np.where(valid, meas.score, 0.0), neginf=0.0, posinf=0.0)
        logits = s / self.temperature - self.rank_decay * rank
        if meas.evidence is not None:
            logits = logits + candidate_logit_features(meas) @ self.logit_weights
        lw = _log_softmax(logits, valid)
        a = self.inlier_logit + inlier_features(meas, self.score_window) @ self.slopes
        if self.min_inlier_prob > 0.0:  # pi_in >= min_inlier_prob
            a = np.maximum(a, np.log(self.min_inlier_prob / (1.0 - self.min_inlier_prob)))
        return lw + _log_sigmoid(a)[:, None], _log_sigmoid(-a)

    def candidate_class(self, meas: Measurements) -> np.ndarray:
        """(N, K) class of each candidate of verified measurements: 0 refined pose,
        1 verified, 2 unverified."""
        return candidate_classes(meas)

    def class_variances(self, meas: Measurements) -> np.ndarray:
        """(N, K, 3) variances in (x, y, heading) of each candidate by its class."""
        sp = np.array([self.sigma_pos_refined_m, self.sigma_pos_m, self.sigma_pos_unverified_m])
        sh = np.array([self.sigma_heading_refined_rad, self.sigma_heading_rad, self.sigma_heading_unverified_rad])
        c = candidate_classes(meas)
        return np.stack([sp[c] ** 2, sp[c] ** 2, sh[c] ** 2], axis=-1)

    @property
    def slopes(self) -> np.ndarray:
        return np.array([self.inlier_logit_slope, self.inlier_margin_slope, self.inlier_window_slope,
                         self.inlier_window_margin_slope, self.inlier_evidence_slope])

    @property
    def logit_weights(self) -> np.ndarray:
        return np.array([self.inlier_gain, self.refined_logit])

    def frame_power(self, meas: Measurements) -> np.ndarray:
        """Per-frame tempering exponent: ``power * (novelty_min + (1 - novelty_min) * novelty)``."""
        p = np.full(len(meas), float(self.power))
        if self.novelty_min < 1.0 and len(meas) > 1:
            p *= self.novelty_min + (1.0 - self.novelty_min) * novelty(meas, self.novelty_window)
        return p

    def prepare(self, meas: Measurements) -> "FrameTerms":
        """Per-frame mixture weights, floors and component covariances of a sequence."""
        m = meas.top(min(self.top_k, meas.k))
        logw, lout = self.log_weights(m)
        logfloor = lout + self.log_floor_density
        power = self.frame_power(m)
        if m.cov is None and m.evidence is not None and self.evidence_scales:
            var = self.class_variances(m)  # (N, K, 3)
            inv = np.zeros(var.shape + (3,))
            idx = np.arange(3)
            inv[..., idx, idx] = 1.0 / var
            return FrameTerms(m.pos_m, m.heading_rad, m.valid, logw, logfloor, power, None, None, 0.0,
                              inv, -0.5 * (3 * LOG2PI + np.log(var).sum(axis=-1)))
        if m.cov is None:
            sp2 = self.sigma_pos_m ** 2
            sh2 = self.sigma_heading_rad ** 2
            return FrameTerms(m.pos_m, m.heading_rad, m.valid, logw, logfloor, power,
                              1.0 / sp2, 1.0 / sh2, float(self.heading_outlier_prob), None, None)
        # a localizer's covariance times cov_scale, plus the floor (min sigmas) in quadrature: the
        # trackers' particles and association need a likelihood no narrower than that
        cov = m.cov * self.cov_scale + np.diag([self.min_sigma_pos_m ** 2] * 2 + [self.min_sigma_heading_rad ** 2])
        _, logdet = np.linalg.slogdet(cov)
        return FrameTerms(m.pos_m, m.heading_rad, m.valid, logw, logfloor, power, None, None, 0.0,
                          np.linalg.inv(cov), -0.5 * (3 * LOG2PI + logdet))


@dataclass
class FrameTerms:
    """A sequence's likelihood terms (see the module doc)."""

    pos_m: np.ndarray        # (N, K, 2)
    heading_rad: np.ndarray  # (N, K)
    valid: np.ndarray        # (N, K)
    logw: np.ndarray         # (N, K) log(pi_in w_k), -inf where invalid
    logfloor: np.ndarray     # (N,) log((1 - pi_in) f_floor)
    power: np.ndarray        # (N,) tempering exponent per frame
    inv_sp2: float | None    # retrieval: 1 / sigma_pos^2
    inv_sh2: float | None    # retrieval: 1 / sigma_heading^2 (von Mises kappa)
    eps_h: float             # retrieval: heading outlier probability
    inv_cov: np.ndarray | None   # covariance case: (N, K, 3, 3)
    log_norm: np.ndarray | None  # covariance case: (N, K) Gaussian log-normaliser

    def __post_init__(self):
        self.cos_h = np.cos(self.heading_rad)
        self.sin_h = np.sin(self.heading_rad)
        self.floor = np.exp(self.logfloor)
        if self.inv_cov is None:
            # log(pi_in w_k) + position normaliser, and the heading mixture's two constants
            self.logc_pos = self.logw + np.log(self.inv_sp2 / (2 * np.pi))
            self.c_vm = (1.0 - self.eps_h) * np.sqrt(self.inv_sh2 / (2 * np.pi))
            self.c_unif = self.eps_h / (2 * np.pi)

    def __len__(self) -> int:
        return len(self.logfloor)

    @property
    def isotropic(self) -> bool:
        return self.inv_cov is None

    def _cov_comp(self, i: int, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        dx = xy[:, 0, None] - self.pos_m[i, None, :, 0]
        dy = xy[:, 1, None] - self.pos_m[i, None, :, 1]
        dh = wrap_rad(heading[:, None] - self.heading_rad[i, None, :])
        # q = einsum("pki,kij,pkj->pk", r, inv_cov[i], r) for r = (dx, dy, dh), as its nine
        # terms (r_a * A_ab) * r_b summed a-major: the order einsum sums them in, so the same
        # values bit for bit (checked on the real data), at half its time on (P, K) arrays
        d, a = (dx, dy, dh), self.inv_cov[i]
        q = np.zeros_like(dx)
        t = np.empty_like(dx)
        for ia in range(3):
            for ib in range(3):
                np.multiply(d[ia], a[:, ia, ib], out=t)
                t *= d[ib]
                q += t
        return self.logw[i] + self.log_norm[i] - 0.5 * q

    def loglik(self, i: int, xy: np.ndarray, heading: np.ndarray, trig: np.ndarray | None = None) -> np.ndarray:
        """Tempered log p(z_i | s) of states (P,). ``trig`` (P, 2): ``(cos, sin)`` of
        ``heading`` where the caller has them already (the particle filter reuses them
        for its output statistics); computed here otherwise.

        Retrieval: every mixture term is ``exp(F @ W_i)`` with the state features
        ``F = (dx, dy, dx^2 + dy^2, 1, cos h, sin h)`` (position relative to the frame's
        first candidate) and per-frame coefficients ``W_i`` (6, 2K) holding, for each
        candidate, its von Mises term and its heading-outlier term
        (:meth:`_loglik_coefficients`): one matrix product and one ``exp`` per frame,
        the particle filter's inner loop."""
        if self.isotropic:
            w, o = self._loglik_coefficients(i)
            f = self._features(len(xy))  # column 3 holds the constant 1
            dx, dy, r2 = f[:, 0], f[:, 1], f[:, 2]
            # per coordinate: (P, 2) arrays broadcast against (2,) ones are several times slower
            np.subtract(xy[:, 0], o[0], out=dx)
            np.subtract(xy[:, 1], o[1], out=dy)
            np.multiply(dx, dx, out=r2)
            r2 += dy * dy
            if trig is None:
                np.cos(heading, out=f[:, 4])
                np.sin(heading, out=f[:, 5])
            else:
                f[:, 4:] = trig
            e = f @ w
            # terms below exp(-700) cannot change the sum (it includes the floor, ~1e-5) but would
            # send exp down its slow underflow / subnormal path
            np.maximum(e, -700.0, out=e)
            np.exp(e, out=e)
            tot = e @ self._ones(e.shape[1])
            tot += self.floor[i]
            np.log(tot, out=tot)  # > 0: every term is at least exp(-700)
            tot *= self.power[i]
            return tot
        c = self._cov_comp(i, xy, heading)
        m = np.maximum(c.max(axis=1), self.logfloor[i])
        tot = m + np.log(np.exp(c - m[:, None]).sum(axis=1) + np.exp(self.logfloor[i] - m))
        return self.power[i] * tot

    def _features(self, n: int) -> np.ndarray:
        """The (n, 6) state-feature buffer of :meth:`loglik`, kept between calls (its
        column 3 is the constant 1; the others are overwritten by every call)."""
        f = self.__dict__.get("_feature_buf")
        if f is None or len(f) != n:
            f = self._feature_buf = np.empty((n, 6))
            f[:, 3] = 1.0
        return f

    def _ones(self, n: int) -> np.ndarray:
        o = getattr(self, "_ones_vec", None)
        if o is None or len(o) != n:
            o = self._ones_vec = np.ones(n)
        return o

    def _loglik_coefficients(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(W_i (6, 2K), origin_i (2,)) of :meth:`loglik`, computed for blocks of
        ``COEF_BLOCK`` frames at a time (bounded memory on any length)."""
        b0 = i - i % COEF_BLOCK
        blk = getattr(self, "_coef_blk", None)
        if blk is None or blk[0] != b0:
            sl = slice(b0, min(b0 + COEF_BLOCK, len(self)))
            o = self.pos_m[sl, 0]                              # (B, 2): centre on the first candidate
            c = self.pos_m[sl] - o[:, None, :]                 # (B, K, 2)
            ok = self.valid[sl]
            c = np.where(ok[..., None], c, 0.0)
            s, kap = self.inv_sp2, self.inv_sh2
            with np.errstate(divide="ignore", invalid="ignore"):
                a0 = np.where(ok, self.logc_pos[sl] - 0.5 * s * np.einsum("bkd,bkd->bk", c, c), -np.inf)
                lvm = np.log(self.c_vm) - kap
                lun = np.log(self.c_unif) if self.c_unif > 0 else -np.inf
            nb, kk = ok.shape
            w = np.zeros((nb, 6, 2 * kk))
            for half in (slice(0, kk), slice(kk, 2 * kk)):
                w[:, 0, half] = s * c[..., 0]
                w[:, 1, half] = s * c[..., 1]
                w[:, 2, half] = -0.5 * s
            # a large finite negative instead of -inf keeps the product free of 0 * inf
            w[:, 3, :kk] = np.maximum(a0 + lvm, -1e300)
            w[:, 3, kk:] = np.maximum(a0 + lun, -1e300)
            w[:, 4, :kk] = np.where(ok, kap * self.cos_h[sl], 0.0)
            w[:, 5, :kk] = np.where(ok, kap * self.sin_h[sl], 0.0)
            blk = (b0, w, o)
            self._coef_blk = blk
        return blk[1][i - b0], blk[2][i - b0]

    def _one_state(self, xy: np.ndarray, heading: np.ndarray):
        """For one state per frame (N, 2), (N,): the log terms of the mixture (full pose
        (N, K), position only with a heading outlier (N, K)), their max m (N,) with the
        floor, and the sum z (N,) of all terms and the floor divided by exp(m)."""
        dx = xy[:, None, 0] - self.pos_m[:, :, 0]
        dy = xy[:, None, 1] - self.pos_m[:, :, 1]
        if self.isotropic:
            ch = np.cos(heading)[:, None] * self.cos_h + np.sin(heading)[:, None] * self.sin_h
            lp = self.logc_pos - 0.5 * self.inv_sp2 * (dx * dx + dy * dy)
            with np.errstate(divide="ignore"):
                lf = lp + np.log(self.c_vm) + self.inv_sh2 * (ch - 1.0)
                lu = lp + np.log(self.c_unif) if self.c_unif > 0 else np.full_like(lp, -np.inf)
        else:
            dh = wrap_rad(heading[:, None] - self.heading_rad)
            r = np.stack([dx, dy, dh], axis=-1)
            lf = self.logw + self.log_norm - 0.5 * np.einsum("nki,nkij,nkj->nk", r, self.inv_cov, r)
            lu = np.full_like(lf, -np.inf)
        m = np.maximum(np.maximum(lf.max(1), lu.max(1)), self.logfloor)
        ef, eu, e0 = np.exp(lf - m[:, None]), np.exp(lu - m[:, None]), np.exp(self.logfloor - m)
        return ef, eu, e0, m, ef.sum(1) + eu.sum(1) + e0

    def path_loglik(self, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Tempered log p(z_i | s_i) (N,) of one state per frame, (N, 2) and (N,)."""
        *_, m, z = self._one_state(xy, heading)
        return self.power * (m + np.log(z))

    def responsibilities(self, xy: np.ndarray, heading: np.ndarray):
        """For one state per frame (N, 2), (N,): posterior probabilities of each
        candidate being the inlier, split into (full pose, position only) for
        retrieval, and of the floor. Returns (r_full (N, K), r_pos_only (N, K), r_floor (N,))."""
        ef, eu, e0, _, z = self._one_state(xy, heading)
        return ef / z[:, None], eu / z[:, None], e0 / z

    def best_component(self, xy: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Max-mixture association for one state per frame: the most likely candidate
        and whether it beats the outlier floor."""
        rf, ru, r0 = self.responsibilities(xy, heading)
        r = rf + ru
        k = np.argmax(r, axis=1)
        return k, r[np.arange(len(k)), k] > r0

    def component_cov(self, i: int, k: int) -> np.ndarray:
        """Covariance (3, 3) of candidate k of frame i, in (x, y, heading)."""
        if self.isotropic:
            return np.diag([1 / self.inv_sp2, 1 / self.inv_sp2, 1 / self.inv_sh2])
        return np.linalg.inv(self.inv_cov[i, k])

    def weights(self, i: int) -> np.ndarray:
        """Normalised mixture weights of frame i's candidates (for sampling)."""
        c = self.logw[i]
        w = np.exp(c - c[np.isfinite(c)].max())
        w[~self.valid[i]] = 0.0
        return w / w.sum()
