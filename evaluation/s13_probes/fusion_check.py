"""The vectorised EM fusion (_Factors.cov_fusion) against the per-frame loop it replaced, on
the smoother's real input of one `carttrack run` (every call of every round): the largest
differences of the poses and covariances. usage: python fusion_check.py CACHE_DIR VIDEO [run options]"""
import sys
from pathlib import Path

import numpy as np

from carttrack import cli
from carttrack.trackers import factor_graph

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from test_tracker_fast_paths import _fusion_loop as loop  # noqa: E402  (the per-frame loop it replaced)

worst = {"calls": 0, "frames": 0, "pose": 0.0, "cov_rel": 0.0, "bits_equal_pose": 0, "bits_equal_cov": 0}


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
