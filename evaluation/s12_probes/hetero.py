"""Probe: per-frame uncertainty cues for PoseNet on one fold (cached models only).
cue1 = cosine distance of the frame's internal feature to its nearest reference frame;
cue2 = distance (m) between the regression and the 1-NN reference pose (same features).
On the validation video (validation model vs training videos) and on the test video (final model vs refs)."""
import sys, numpy as np
from scipy.stats import spearmanr
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.registry import make_localizer
from carttrack.localizers.training import xyuv_to_pose
from carttrack.localizers.posenet import _predict

V = int(sys.argv[1]); name = sys.argv[2] if len(sys.argv) > 2 else "posenet"
ds = load_dataset("/work/shared/egocart")
refs = [ds.video(r) for r in ds.labelled_ids if r != V]
test = ds.video(V)
loc = make_localizer("posenet", default_cache_dir(), seed=0).fit(refs)
train_v, val_v = loc._split

def l2n(a): return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)

def cues(net_val, q, pool):
    F = l2n(np.concatenate([loc.internal_features(v, net_val) for v in pool]))
    P = np.concatenate([v.pos_m for v in pool])
    fq = l2n(loc.internal_features(q, net_val))
    S = fq @ F.T
    nn = S.argmax(1)
    c1 = 1 - S[np.arange(len(fq)), nn]
    net = loc.val_net if net_val else loc.net
    pos, head = xyuv_to_pose(_predict(net, loc._inputs(q), loc._chunk))
    c2 = np.linalg.norm(pos - P[nn], axis=1)
    err = np.linalg.norm(pos - q.pos_m, axis=1)
    return c1, c2, err

for tag, args in (("val", (True, val_v, train_v)), ("test", (False, test, refs))):
    c1, c2, err = cues(*args)
    print(f"fold {V} {tag}: n={len(err)} mean err {err.mean():.2f} m; spearman(err, nn-dist) "
          f"{spearmanr(err, c1)[0]:.2f}, spearman(err, disagreement) {spearmanr(err, c2)[0]:.2f}")
    for c, nm in ((c1, "nn-dist"), (c2, "disagree")):
        q = np.quantile(c, [0, .2, .4, .6, .8, 1])
        b = np.clip(np.searchsorted(q, c, side="right") - 1, 0, 4)
        print("   ", nm, " ".join(f"q{k}: rms {np.sqrt((err[b == k] ** 2).mean()):.2f}" for k in range(5)))
    np.savez(f"/tmp/s12/het_{V}_{tag}.npz", c1=c1, c2=c2, err=err)
