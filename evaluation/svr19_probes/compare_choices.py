"""Validation-video MSE (standardised units, the new selection's table) of the old choice (grouped CV,
svr.LEGACY_CV) against the new one (select="validation"), per fold and target, from the measurement
cache's fit records only (nothing is fitted; the test video is not scored). Usage:
python compare_choices.py [VIDEOS]  (default 0,1,2,4,6)"""
import json
import sys

from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.svr import LEGACY_CV
from carttrack.protocol import FoldLocalizer, lovo_folds

videos = [int(v) for v in (sys.argv[1] if len(sys.argv) > 1 else "0,1,2,4,6").split(",")]
ds = load_dataset("/work/shared/egocart")
cache = default_cache_dir()
for name in ("svr-posenet", "svr-triplet"):
    for test, refs in lovo_folds(ds, videos):
        recs = []
        for opts in ({}, LEGACY_CV):
            f = FoldLocalizer(cache, 10, 0, persist=True, **opts)
            p = f._paths(name, f._new(name), test, refs)["info"]
            recs.append(json.loads(p.read_text())["report"] if p.is_file() else None)
        new, old = recs
        if new is None:
            print(f"{name} fold {test.video_id}: new selection not run")
            continue
        tab = new["val_mse"]
        cells = []
        for j, t in enumerate("xyuv"):
            n = new[t]["val_mse_std_units"]
            if old is None:
                cells.append(f"{t} {n:.4f} (old: not run)")
                continue
            C, g = old[t]["C"], old[t]["gamma"]
            try:
                o = tab["mse"][j][tab["gamma"].index(round(g, 6))][tab["C"].index(C)]
            except ValueError:
                o = float("nan")
            cells.append(f"{t} {o:.4f} -> {n:.4f} (C {C:g} -> {new[t]['C']:g}, g {g:g} -> {new[t]['gamma']:g})")
        print(f"{name} fold {test.video_id} (validation video {refs[-1].video_id}, {new['val_frames']} frames): "
              + "; ".join(cells))
