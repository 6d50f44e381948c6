"""Probe: PoseNet + trackers (odometry on) with the constant mcd covariance vs a per-frame one scaled by
the regression / 1-NN disagreement cue, the scale fitted on the validation video only."""
import sys, numpy as np
from dataclasses import replace
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.registry import make_localizer
from carttrack.localizers.training import xyuv_to_pose, residuals
from carttrack.localizers.posenet import _predict
from carttrack.metrics import frame_errors
from carttrack.protocol import FoldLocalizer, make_odometry, store_context
from carttrack.trackers import make_tracker

videos = [int(v) for v in sys.argv[1].split(",")]
ds = load_dataset("/work/shared/egocart"); cache = default_cache_dir()
vo = make_odometry(cache); folds = FoldLocalizer(cache, 10, 0, persist=True)
def l2n(a): return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
def cue(loc, val, q, pool):
    F = l2n(np.concatenate([loc.internal_features(v, val) for v in pool])); P = np.concatenate([v.pos_m for v in pool])
    nn = (l2n(loc.internal_features(q, val)) @ F.T).argmax(1)
    pos, head = xyuv_to_pose(_predict(loc.val_net if val else loc.net, loc._inputs(q), loc._chunk))
    return np.linalg.norm(pos - P[nn], axis=1), pos, head
def fit_scale(c, res, cov, nb=10):
    m2p = np.einsum("ni,ij,nj->n", res[:, :2], np.linalg.inv(cov[:2, :2]), res[:, :2]) / 2
    m2h = res[:, 2] ** 2 / cov[2, 2]
    edges = np.quantile(c, np.linspace(0, 1, nb + 1)); b = np.clip(np.searchsorted(edges, c, side="right") - 1, 0, nb - 1)
    ctr = np.array([np.median(c[b == k]) for k in range(nb)])
    out = {}
    for tag, f in (("mean", np.mean), ("median", lambda a: np.median(a) / np.log(2))):  # median chi2_2/2 = ln 2; chi2_1 median 0.455
        sp = np.maximum.accumulate([f(m2p[b == k]) for k in range(nb)])
        sh = np.maximum.accumulate([f(m2h[b == k]) * (np.log(2) / 0.4549 if tag == "median" else 1) for k in range(nb)])
        out[tag] = (ctr, sp, sh)
    return out
def apply(cov, c, sc):
    ctr, sp, sh = sc
    s2p, s2h = np.interp(c, ctr, sp), np.interp(c, ctr, sh)
    S = np.stack([np.sqrt(s2p), np.sqrt(s2p), np.sqrt(s2h)], 1)
    return (cov[None] * S[:, :, None] * S[:, None, :])[:, None]
sums = {}
for V in videos:
    refs = [ds.video(r) for r in ds.labelled_ids if r != V]; test = ds.video(V)
    loc = make_localizer("posenet", cache, seed=0).fit(refs); train_v, val_v = loc._split
    cv, pv, hv = cue(loc, True, val_v, train_v); res = residuals(pv, hv, val_v)
    scales = fit_scale(cv, res, loc.cov)
    ct, _, _ = cue(loc, False, test, refs)
    m0 = next(iter(folds.localize_all("posenet", test, refs).values())).measurements
    vq = vo.estimate(test, refs)
    ctx = store_context("posenet", refs, cache, 10, 0, calibrate=False, odometry=vo)
    for var in ("mcd", "mean", "median"):
        cov = m0.cov if var == "mcd" else apply(loc.cov, ct, scales[var])
        m = replace(m0, cov=cov, odometry=vq)
        for tr in ("smoother", "pf"):
            p, o = frame_errors(make_tracker(tr, replace(ctx)).track(m), test)
            sums.setdefault(f"{var}/{tr}", []).append((len(p), p.sum(), o.sum()))
            print(f"fold {V} {var:>6} {tr:>8}: {p.mean():.2f} m {o.mean():.1f} deg", flush=True)
    print("  scale pos", np.round(np.sqrt(scales["median"][1]), 2), flush=True)
for k, r in sums.items():
    n = sum(a for a, _, _ in r); print(f"pooled {k}: {sum(b for _, b, _ in r) / n:.3f} m {sum(c for _, _, c in r) / n:.2f} deg")
