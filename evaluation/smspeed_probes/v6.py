# Probe of helper smspeed (2026-12-16), kept for the record of evaluation/results_tracker_speed.md: run at 216704b: one fold (video argv[1]) with verification, the smoother with dogleg (the default configs) and with lm (/tmp/smspeed/cfg_lm: configs/*.toml with optimizer = "lm").
# SEQ.pkl: the speed sequence and its StoreContext, pickled as tracker_speed.py does (/tmp/smspeed/seq.pkl).
"""One fold (video given), verify on, smoother with dogleg (default configs) vs lm (cfg_lm): objective, errors, where they differ."""
import sys
sys.path.insert(0, "/work/wt/smspeed")
import numpy as np
from pathlib import Path
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import evaluate_lovo
ds = load_dataset(Path("/work/shared/egocart"))
v = int(sys.argv[1])
out = {}
for name, cd in (("dogleg", None), ("lm", Path("/tmp/smspeed/cfg_lm"))):
    ev = evaluate_lovo(ds, ["cnn"], ["smoother"], 10, default_cache_dir(), 0, videos=[v], verify=True, config_dir=cd)
    r = ev.get("cnn+smoother", v)
    out[name] = r
    x = r.raw_trajectory.extra if r.raw_trajectory is not None else r.trajectory.extra
    print(name, "pos", r.pe.mean().round(4), "ori", r.oe.mean().round(3), "obj", round(x["objective"], 2), "start", x["start"],
          {k: round(val, 1) for k, val in x["objectives"].items()}, "rounds", x["rounds"], flush=True)
d, l = out["dogleg"], out["lm"]
diff = d.oe - l.oe
idx = np.argsort(-np.abs(diff))[:10]
print("largest orientation differences (frame, dogleg, lm deg):", [(int(i), round(float(d.oe[i]), 1), round(float(l.oe[i]), 1)) for i in idx])
print("frames with ori diff > 5 deg:", int((np.abs(diff) > 5).sum()), "of", len(diff), "; pos diff > 0.1 m:", int((np.abs(d.pe - l.pe) > 0.1).sum()))
