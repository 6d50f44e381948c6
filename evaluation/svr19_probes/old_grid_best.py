"""From the stored validation-MSE tables (nothing fitted): per fold and target, the best validation MSE over
the old grid's points (C in {1, 10, 100}, gamma in {0.125, 0.5, 2, 8}) against the whole new grid, and the
CV's actual choice (svr.LEGACY_CV's record). Usage: old_grid_best.py NAME"""
import json
import sys

import numpy as np

from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.svr import LEGACY_CV
from carttrack.protocol import FoldLocalizer, lovo_folds

name = sys.argv[1]
ds = load_dataset("/work/shared/egocart")
NEW = {"c_grid": [0.3, 1, 3, 10, 30, 100, 300], "gamma_grid": [0.125, 0.25, 0.5, 1, 2, 4, 8], "grid_samples": 3000,
       "select": "validation"}
for test, refs in lovo_folds(ds, None):
    recs = []
    for opts in (NEW, LEGACY_CV):
        f = FoldLocalizer(default_cache_dir(), 10, 0, persist=True, **opts)
        recs.append(json.loads(f._paths(name, f._new(name), test, refs)["info"].read_text())["report"])
    new, old = recs
    tab = new["val_mse"]
    ci = [tab["C"].index(c) for c in (1, 10, 100)]
    gi = [tab["gamma"].index(g) for g in (0.125, 0.5, 2, 8)]
    cells = []
    for j, t in enumerate("xyuv"):
        m = np.array(tab["mse"][j])
        cv = m[tab["gamma"].index(round(old[t]["gamma"], 6)), tab["C"].index(old[t]["C"])]
        cells.append(f"{t} cv {cv:.4f} / old grid best {m[np.ix_(gi, ci)].min():.4f} / new {m.min():.4f}")
    print(f"{name} fold {test.video_id}: " + "; ".join(cells))
