"""The vectorised EM fusion (_Factors.cov_fusion) against the per-frame loop it replaced, on
the smoother's real input of one `carttrack run` (every call of every round): the largest
differences of the poses and covariances. usage: python fusion_check.py CACHE_DIR VIDEO [run options]"""
import sys

import numpy as np

from carttrack import cli
from carttrack.angles import wrap_rad
from carttrack.trackers import factor_graph

worst = {"calls": 0, "frames": 0, "pose": 0.0, "cov_rel": 0.0, "bits_equal_pose": 0, "bits_equal_cov": 0}


def loop(fac, est, rp, min_resp):
    """The per-frame loop of main before (b/c it replaced), returning arrays."""
    t, p = fac.terms, fac.terms.power
    idx, poses, covs = [], [], []
    for i in np.nonzero(rp.sum(1) >= min_resp)[0]:
        ks = np.nonzero(rp[i] > 1e-6)[0]
        c = np.column_stack([t.pos_m[i, ks], est[i, 2] + wrap_rad(t.heading_rad[i, ks] - est[i, 2])])
        lam = rp[i, ks, None, None] * t.inv_cov[i, ks] * p[i]
        info = lam.sum(0)
        mean = np.linalg.solve(info, np.einsum("kij,kj->i", lam, c))
        r = factor_graph._rot3(float(mean[2]))
        cov = r.T @ np.linalg.inv(info) @ r
        idx.append(int(i))
        poses.append([float(mean[0]), float(mean[1]), float(wrap_rad(mean[2]))])
        covs.append(0.5 * (cov + cov.T))
    return np.array(idx, int), np.array(poses).reshape(-1, 3), np.array(covs).reshape(-1, 3, 3)


orig = factor_graph._Factors.cov_fusion


def both(self, est, rp, min_resp):
    got = orig(self, est, rp, min_resp)
    ref = loop(self, est, rp, min_resp)
    assert np.array_equal(got[0], ref[0])
    worst["calls"] += 1
    worst["frames"] += len(ref[0])
    worst["pose"] = max(worst["pose"], float(np.abs(got[1] - ref[1]).max(initial=0)))
    rel = np.abs(got[2] - ref[2]).max(axis=(1, 2)) / np.abs(ref[2]).max(axis=(1, 2))
    worst["cov_rel"] = max(worst["cov_rel"], float(rel.max(initial=0)))
    worst["bits_equal_pose"] += int(np.all(got[1] == ref[1], axis=1).sum())
    worst["bits_equal_cov"] += int(np.all(got[2] == ref[2], axis=(1, 2)).sum())
    return got


factor_graph._Factors.cov_fusion = both
cache, video, *rest = sys.argv[1:]
rc = cli.main(["run", video, "--cache", cache, "--no-plot", "--no-progress", "--out", cache + "/t.csv"] + rest)
print(worst)
sys.exit(rc)
