"""Fit the measurement model's scales from labelled reference data.

``StoreContext.calibration`` holds (measurements, video) pairs: each reference video
localized against the *other* reference videos, with its ground truth (the query
video's labels are never used). :func:`fit_measurement_model` maximises the
likelihood of the ground-truth poses under the mixture of
:mod:`carttrack.trackers.measurement_models`::

    sum_frames log [ pi_in(score_0) sum_k w_k(score, rank) N(gt; c_k, Sigma) + (1 - pi_in) f_floor ]

over

* retrieval (no covariance): the inlier position std ``sigma_pos_m``, heading std
  ``sigma_heading_rad`` and ``heading_outlier_prob``, the softmax ``temperature``
  over similarities, the ``rank_decay``, for geometrically verified measurements the
  weight logits of the inlier count (``inlier_gain``) and of a refined pose
  (``refined_logit``), and the logistic outlier model (``inlier_logit`` and its slopes
  in the top similarity, the top-K margin, their trailing means and the verified
  inlier count);
* a localizer with its own covariance: ``cov_scale`` (how much to inflate it) and the
  same weight / outlier parameters;
* geometrically verified retrieval (every pair carries ``Measurements.evidence``):
  Gaussian position and wrapped-heading scales per candidate class (a pose refined
  from bearings, a verified candidate, an unverified one) instead of the single
  scale and heading tail, and the same weight / outlier parameters.

``f_floor`` (the walkable area from the map prior) and ``likelihood_power`` (a
tracking choice, not a per-frame property) are not fitted.
"""
from __future__ import annotations

import hashlib
import json
import logging
from collections import OrderedDict
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..angles import wrap_rad
from ..cache import atomic_write_text, code_digest, stable_hash
from ..config import MeasurementConfig
from ..measurement import Measurements
from . import measurement_models
from .measurement_models import (LOG2PI, N_LOGIT_FEATURES, MeasurementModel, _log_sigmoid, _log_softmax,
                                 candidate_classes, candidate_logit_features, inlier_features)

log = logging.getLogger(__name__)

FEATURE_SCALE = 20.0
MAX_FRAMES = 5000  # frames used for the fit (evenly strided); plenty for 7 parameters
_CACHE: "OrderedDict[str, MeasurementModel]" = OrderedDict()  # fits by content of (data, config, area)
_CACHE_SIZE = 32


def _key(pairs, cfg: MeasurementConfig, area_m2: float) -> str:
    h = hashlib.sha1()
    h.update(repr((sorted(asdict(cfg).items()), round(float(area_m2), 6))).encode())
    for meas, video in pairs:
        ev = meas.evidence
        for a in (meas.pos_m, meas.heading_rad, meas.score, meas.valid, meas.cov, video.pos_m, video.heading_rad,
                  None if ev is None else ev.inliers, None if ev is None else ev.refined):
            if a is not None:
                h.update(np.ascontiguousarray(a).tobytes())
        h.update(b"|")
    return h.hexdigest()


def _gather(pairs, top_k: int, window: int):
    d2, dh2, score, valid, res, inv, feats, lfeats, classes, dhw2 = [], [], [], [], [], [], [], [], [], []
    have_evidence = True
    have_cov = None
    sources = set()
    for meas, video in pairs:
        if video.pos_m is None or len(meas) == 0:
            continue
        if list(meas.names) != list(video.names):
            raise ValueError(f"calibration measurements do not match video {video.video_id}'s frames")
        m = meas.top(top_k)
        hc = m.cov is not None
        if have_cov is None:
            have_cov = hc
        elif have_cov != hc:
            raise ValueError("calibration mixes measurements with and without covariance")
        sources.add(m.source)
        feats.append(inlier_features(m, window))
        lfeats.append(candidate_logit_features(m))
        classes.append(candidate_classes(m))
        have_evidence &= m.evidence is not None
        dp = m.pos_m - video.pos_m[:, None, :]
        dh = wrap_rad(m.heading_rad - video.heading_rad[:, None])
        d2.append(np.sum(dp * dp, axis=-1))
        dh2.append(2.0 * (1.0 - np.cos(dh)) if not hc else dh * dh)  # von Mises chord for retrieval
        dhw2.append(dh * dh)
        score.append(np.where(m.valid, m.score, -np.inf))
        valid.append(m.valid)
        if hc:
            r = np.concatenate([dp, dh[..., None]], axis=-1)
            res.append(r)
            inv.append(np.linalg.inv(m.cov + np.eye(3) * 1e-9))
    if not d2:
        return None
    kmax = max(x.shape[1] for x in d2)

    def pad(arrs, fill):
        out = []
        for a in arrs:
            if a.shape[1] < kmax:
                w = [(0, 0), (0, kmax - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
                a = np.pad(a, w, constant_values=fill)
            out.append(a)
        return np.concatenate(out)

    g = dict(d2=pad(d2, 0.0), dh2=pad(dh2, 0.0), score=pad(score, -np.inf), valid=pad(valid, False),
             feats=np.concatenate(feats), lfeats=pad(lfeats, 0.0), have_cov=bool(have_cov), sources=sorted(sources),
             classes=pad(classes, 2), dhw2=pad(dhw2, 0.0), have_evidence=bool(have_evidence and not have_cov))
    if have_cov:
        r = pad(res, 0.0)
        iv = pad(inv, 0.0)
        g["maha"] = np.einsum("nki,nkij,nkj->nk", r, iv, r)
        g["logdet"] = -np.linalg.slogdet(iv + (~g["valid"])[..., None, None] * np.eye(3))[1]
    n = len(g["d2"])
    if n > MAX_FRAMES:
        idx = np.linspace(0, n - 1, MAX_FRAMES).round().astype(int)
        for key in ("d2", "dh2", "score", "valid", "maha", "logdet", "feats", "lfeats", "classes", "dhw2"):
            if key in g:
                g[key] = g[key][idx]
    return g


def _mixture_nll(g, log_floor_density):
    """The negative mean log-likelihood of the ground truth and its exact gradient.

    ``nll(comp, dcomp, log_tau, rho, a0, slopes, beta)``: ``comp`` (N, K) is log p(gt | c_k)
    and ``dcomp`` its derivatives (list of (N, K)) w.r.t. the component parameters;
    ``beta`` the weights of the per-candidate logit features (inlier gain, refined
    logit); returns (value, gradient over [component params, log_tau, rho, a0, slopes, beta])."""
    valid = g["valid"]
    s = np.nan_to_num(np.where(valid, g["score"], 0.0), neginf=0.0, posinf=0.0)
    feats = g["feats"] * FEATURE_SCALE  # slopes are optimised in units of 1/FEATURE_SCALE (better conditioned)
    rank = np.broadcast_to(np.arange(valid.shape[1])[None, :], valid.shape)
    lf = g["lfeats"]
    n = len(s)

    def nll(comp, dcomp, log_tau, rho, a0, slopes, beta):
        tau = np.exp(log_tau)
        lw = _log_softmax(s / tau - rho * rank + lf @ np.asarray(beta, float), valid)
        c = np.where(valid, lw + comp, -np.inf)
        m = c.max(axis=1)
        e = np.exp(c - m[:, None])
        se = e.sum(axis=1)
        lse = m + np.log(se)
        r = e / se[:, None]                      # which candidate, given an inlier
        w = np.exp(lw)
        a = a0 + feats @ np.asarray(slopes, float)
        A = _log_sigmoid(a) + lse
        B = _log_sigmoid(-a) + log_floor_density
        ll = np.logaddexp(A, B)
        q = np.exp(A - ll)                       # posterior inlier probability
        qr = q[:, None] * r
        dlogit = q[:, None] * (r - w)
        da = q - np.exp(_log_sigmoid(a))
        grad = [-np.sum(qr * d) / n for d in dcomp]
        grad += [-np.sum(dlogit * (-s / tau)) / n, -np.sum(dlogit * (-rank)) / n, -np.sum(da) / n]
        grad += list(-(feats.T @ da) / n)
        grad += list(-np.einsum("nk,nkm->m", dlogit, lf) / n)
        return -np.mean(ll), np.array(grad)

    return nll


def _slopes(x) -> dict:
    return dict(zip(("inlier_logit_slope", "inlier_margin_slope", "inlier_window_slope",
                     "inlier_window_margin_slope", "inlier_evidence_slope"), (float(v) * FEATURE_SCALE for v in x)))


N_SLOPES = 5


def _beta(x) -> dict:
    return dict(zip(("inlier_gain", "refined_logit"), (float(v) for v in x)))


BETA_BOUNDS = [(0.0, 5.0), (-5.0, 5.0)]


def fit_measurement_model(pairs: list[tuple[Measurements, object]], cfg: MeasurementConfig,
                          area_m2: float, cache_dir: Path | None = None) -> MeasurementModel:
    """The measurement model for a store: fitted from ``pairs`` when there are any and
    ``cfg.calibrate`` is set, else the config's defaults. With ``cache_dir`` a fit is
    kept on disk (:func:`_fit_path`: keyed by the pairs' content, the config, the area,
    the fitting code and scipy's version) and read back by later runs."""
    base = MeasurementModel.from_config(cfg, area_m2)
    if not cfg.calibrate or not pairs:
        return base.with_(info={"calibrated": False, "reason": "no calibration data" if cfg.calibrate
                                else "calibrate = false"})
    key = _key(pairs, cfg, area_m2)
    if key in _CACHE:  # the same store and config (e.g. several trackers of one fold): same fit
        _CACHE.move_to_end(key)
        return _CACHE[key]
    path = _fit_path(cache_dir, key)
    model = _read_fit(path)
    if model is None:
        model = _fit(pairs, cfg, base)
        if path is not None:
            atomic_write_text(path, json.dumps({"params": model.params(), "info": model.info}, default=_plain))
    _CACHE[key] = model
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return model


def _code_digest() -> str:
    """Digest of the fitting code (this module and the model's): a changed fit or model
    never reads an older fit back."""
    return code_digest(__file__, measurement_models.__file__)


def _fit_path(cache_dir: Path | None, key: str) -> Path | None:
    if cache_dir is None:
        return None
    import scipy
    name = stable_hash({"data": key, "code": _code_digest(), "scipy": scipy.__version__, "numpy": np.__version__,
                        "v": 1})
    return Path(cache_dir) / "models" / "measurement" / f"fit-{name}.json"


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def _read_fit(path: Path | None) -> MeasurementModel | None:
    """A fit written by :func:`fit_measurement_model`, or None (absent or unreadable)."""
    if path is None or not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        return MeasurementModel(**d["params"], info=d["info"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        log.warning("unreadable measurement-model fit %s (%s): refitting", path, e)
        return None


def _fit(pairs, cfg: MeasurementConfig, base: MeasurementModel) -> MeasurementModel:
    g = _gather(pairs, cfg.top_k, cfg.score_window)
    if g is None or len(g["d2"]) < 20:
        return base.with_(info={"calibrated": False, "reason": "too few labelled calibration frames"})
    lfd = base.log_floor_density
    slopes0 = [v / FEATURE_SCALE for v in (cfg.inlier_logit_slope, cfg.inlier_margin_slope,
                                           cfg.inlier_window_slope, cfg.inlier_window_margin_slope,
                                           cfg.inlier_evidence_slope)]
    slope_bounds = [(-200.0 / FEATURE_SCALE, 200.0 / FEATURE_SCALE)] * N_SLOPES
    beta0 = [cfg.inlier_gain, cfg.refined_logit]
    assert len(beta0) == N_LOGIT_FEATURES
    mix = _mixture_nll(g, lfd)
    lsp_lo = np.log(cfg.min_sigma_pos_m)
    lsh_lo = np.log(np.radians(cfg.min_sigma_heading_deg))
    if g["have_evidence"]:
        model, r = _fit_classes(g, cfg, base, mix, slopes0, slope_bounds, beta0, lsp_lo, lsh_lo)
    elif not g["have_cov"]:
        d2, dh2 = g["d2"], g["dh2"]

        def f(th):
            lsp, lsh, ltau, rho, le, a0 = th[:6]
            eps = 1.0 / (1.0 + np.exp(-le))
            zp = d2 * np.exp(-2 * lsp)
            zh = dh2 * np.exp(-2 * lsh)
            lpos = -0.5 * zp - (LOG2PI + 2 * lsp)
            lvm = np.log1p(-eps) - 0.5 * zh - 0.5 * LOG2PI - lsh
            lu = np.log(eps) - LOG2PI
            lh = np.logaddexp(lvm, lu)
            hv = np.exp(lvm - lh)                # share of the von Mises part of the heading density
            v = np.exp(lvm) / (1.0 - eps)        # the von Mises density itself
            dcomp = [zp - 2.0, hv * (zh - 1.0), eps * (1 - eps) * (1.0 / (2 * np.pi) - v) / np.exp(lh)]
            val, gr = mix(lpos + lh, dcomp, ltau, rho, a0, th[6:6 + N_SLOPES], th[6 + N_SLOPES:])
            # reorder: dcomp gave [lsp, lsh, le]; parameters are [lsp, lsh, ltau, rho, le, a0, slopes]
            return val, np.concatenate([gr[:2], gr[3:5], gr[2:3], gr[5:]])

        e0 = min(max(cfg.heading_outlier_prob, 1e-3), 0.5)
        x0 = [np.log(cfg.sigma_pos_m), np.log(np.radians(cfg.sigma_heading_deg)), np.log(cfg.temperature),
              cfg.rank_decay, np.log(e0 / (1 - e0)), cfg.inlier_logit, *slopes0, *beta0]
        bounds = [(lsp_lo, np.log(5.0)), (lsh_lo, np.log(np.pi / 2)), (np.log(1e-3), np.log(10.0)),
                  (0.0, 3.0), (np.log(1e-3 / (1 - 1e-3)), 0.0), (-6.0, 8.0)] + slope_bounds + BETA_BOUNDS
        x0 = [min(max(v, lo), hi) for v, (lo, hi) in zip(x0, bounds)]
        from scipy.optimize import minimize  # here: a cached fit never imports it (0.6 s)
        r = minimize(f, x0, method="L-BFGS-B", jac=True, bounds=bounds)
        lsp, lsh, ltau, rho, le, a0 = r.x[:6]
        model = base.with_(sigma_pos_m=float(np.exp(lsp)), sigma_heading_rad=float(np.exp(lsh)),
                           temperature=float(np.exp(ltau)), rank_decay=float(rho),
                           heading_outlier_prob=float(1 / (1 + np.exp(-le))), inlier_logit=float(a0),
                           **_slopes(r.x[6:6 + N_SLOPES]), **_beta(r.x[6 + N_SLOPES:]), calibrated=True)
    else:
        maha, logdet = g["maha"], g["logdet"]

        def f(th):
            lal, ltau, rho, a0 = th[:4]
            z = maha * np.exp(-lal)
            comp = -0.5 * (z + 3 * LOG2PI + logdet + 3 * lal)
            return mix(comp, [0.5 * z - 1.5], ltau, rho, a0, th[4:4 + N_SLOPES], th[4 + N_SLOPES:])

        x0 = [np.log(cfg.cov_scale), np.log(cfg.temperature), cfg.rank_decay, cfg.inlier_logit, *slopes0, *beta0]
        bounds = [(np.log(1e-2), np.log(1e3)), (np.log(1e-3), np.log(10.0)), (0.0, 3.0),
                  (-6.0, 8.0)] + slope_bounds + BETA_BOUNDS
        x0 = [min(max(v, lo), hi) for v, (lo, hi) in zip(x0, bounds)]
        from scipy.optimize import minimize  # here: a cached fit never imports it (0.6 s)
        r = minimize(f, x0, method="L-BFGS-B", jac=True, bounds=bounds)
        lal, ltau, rho, a0 = r.x[:4]
        model = base.with_(cov_scale=float(np.exp(lal)), temperature=float(np.exp(ltau)), rank_decay=float(rho),
                           inlier_logit=float(a0), **_slopes(r.x[4:4 + N_SLOPES]), **_beta(r.x[4 + N_SLOPES:]),
                           calibrated=True)
    info = {"calibrated": True, "frames": int(len(g["d2"])), "evidence_scales": g["have_evidence"],
            "pairs": len(pairs), "nll": float(r.fun),
            "sources": g["sources"], "converged": bool(r.success)}
    log.info("calibrated measurement model on %d frames: %s", info["frames"],
             {k: round(v, 4) if isinstance(v, float) else v for k, v in model.params().items()})
    return model.with_(info=info)


def _fit_classes(g, cfg: MeasurementConfig, base: MeasurementModel, mix, slopes0, slope_bounds, beta0, lsp_lo,
                 lsh_lo):
    """Verified retrieval: Gaussian position / wrapped-heading scales per candidate class
    (0 refined, 1 verified, 2 unverified) and the weight / outlier parameters."""
    d2, dh2, cls = g["d2"], g["dhw2"], g["classes"]
    masks = [cls == c for c in range(3)]

    def f(th):
        ls = th[:6]  # (lsp, lsh) per class
        lsp = np.choose(cls, ls[0::2])
        lsh = np.choose(cls, ls[1::2])
        zp = d2 * np.exp(-2 * lsp)
        zh = dh2 * np.exp(-2 * lsh)
        comp = -0.5 * (zp + zh) - (LOG2PI + 2 * lsp) - 0.5 * LOG2PI - lsh
        dcomp = []
        for m in masks:
            dcomp += [np.where(m, zp - 2.0, 0.0), np.where(m, zh - 1.0, 0.0)]
        return mix(comp, dcomp, th[6], th[7], th[8], th[9:9 + N_SLOPES], th[9 + N_SLOPES:])

    sp0, sh0 = np.log(cfg.sigma_pos_m), np.log(np.radians(cfg.sigma_heading_deg))
    x0 = [np.log(0.2), np.log(np.radians(2.0)), np.log(0.3), np.log(np.radians(3.0)), sp0, sh0,
          np.log(cfg.temperature), cfg.rank_decay, cfg.inlier_logit, *slopes0, *beta0]
    sb = [(lsp_lo, np.log(5.0)), (lsh_lo, np.log(np.pi))] * 3
    bounds = sb + [(np.log(1e-3), np.log(10.0)), (0.0, 3.0), (-6.0, 8.0)] + slope_bounds + BETA_BOUNDS
    x0 = [min(max(v, lo), hi) for v, (lo, hi) in zip(x0, bounds)]
    from scipy.optimize import minimize
    r = minimize(f, x0, method="L-BFGS-B", jac=True, bounds=bounds)
    e = np.exp(r.x[:6])
    model = base.with_(sigma_pos_refined_m=float(e[0]), sigma_heading_refined_rad=float(e[1]),
                       sigma_pos_m=float(e[2]), sigma_heading_rad=float(e[3]), sigma_pos_unverified_m=float(e[4]),
                       sigma_heading_unverified_rad=float(e[5]), temperature=float(np.exp(r.x[6])),
                       rank_decay=float(r.x[7]), inlier_logit=float(r.x[8]), **_slopes(r.x[9:9 + N_SLOPES]),
                       **_beta(r.x[9 + N_SLOPES:]), evidence_scales=True, calibrated=True)
    return model, r
