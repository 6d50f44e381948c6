"""CPU seconds of the SVR part of each fold's training (selection + the two SVR fits, without the feature
model), as recorded in the cached SVR models, for the new default and svr.LEGACY_CV. Usage: svr_cpu.py [VIDEOS]"""
import json
import sys

from carttrack.cache import default_cache_dir, load_npz
from carttrack.data import load_dataset
from carttrack.localizers.registry import make_localizer
from carttrack.localizers.svr import LEGACY_CV
from carttrack.protocol import lovo_folds

videos = [int(v) for v in (sys.argv[1] if len(sys.argv) > 1 else "0,1,2,4,6").split(",")]
ds = load_dataset("/work/shared/egocart")
for name in ("svr-posenet", "svr-triplet"):
    for label, opts in (("validation", {}), ("cv (legacy)", LEGACY_CV)):
        cells = []
        for test, refs in lovo_folds(ds, videos):
            loc = make_localizer(name, default_cache_dir(), **opts)
            p = loc.models.path("svr", loc.train_params(), loc.models.reference_key(refs), "npz")
            if not p.is_file():
                cells.append(f"{test.video_id}: -")
                continue
            z = load_npz(p)
            rep = json.loads(str(z["report"]))
            sel = f", selection {rep['select_cpu_s']:.0f}" if "select_cpu_s" in rep else ""
            cells.append(f"{test.video_id}: {float(z['train_cpu_s']):.0f}{sel}")
        print(f"{name} {label}: SVR CPU s per fold " + "; ".join(cells))
