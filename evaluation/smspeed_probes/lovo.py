# Probe of helper smspeed (2026-12-16), kept for the record of evaluation/results_tracker_speed.md: the 'before' leave-one-video-out runs (the same code as tracker_speed.py's LOVO_CHILD). usage: lovo.py ROOT OUT_PREFIX [--synthetic]
# SEQ.pkl: the speed sequence and its StoreContext, pickled as tracker_speed.py does (/tmp/smspeed/seq.pkl).
"""LOVO accuracy of one checkout: usage lovo.py ROOT OUT_PREFIX [--synthetic]. Real: verification both (off and on),
odometry default (on). Writes OUT_PREFIX.json (exact means) and OUT_PREFIX.md (the error table)."""
import json, os, sys, time, datetime
sys.path.insert(0, sys.argv[1])
from pathlib import Path
import carttrack
assert str(Path(carttrack.__file__).resolve()).startswith(str(Path(sys.argv[1]).resolve())), carttrack.__file__
from carttrack.cache import default_cache_dir, atomic_write_text
from carttrack.data import load_dataset
from carttrack.protocol import evaluate_lovo
from carttrack.reports import markdown_table
cache = default_cache_dir()
syn = "--synthetic" in sys.argv
if syn:
    from carttrack.synthetic import SyntheticConfig, ensure_synthetic_store
    data = ensure_synthetic_store(cache, SyntheticConfig(seed=0), progress=False)
else:
    data = Path("/work/shared/egocart")
ds = load_dataset(data)
t0 = time.perf_counter(); c0 = time.process_time(); l0 = os.getloadavg()
ev = evaluate_lovo(ds, ["cnn"], ["none", "pf", "smoother", "fixedlag"], 10, cache, 0, progress=False,
                   **({} if syn else {"verify": "both"}))
out = {"root": sys.argv[1], "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
       "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "load_start": l0, "load_end": os.getloadavg(),
       "methods": {}}
for m in ev.methods:
    out["methods"][m] = {str("all" if v is None else v): [ev.stats(m, v).pos_mean_m, ev.stats(m, v).ori_mean_deg]
                         for v in [*ev.videos, None]}
atomic_write_text(Path(sys.argv[2] + ".json"), json.dumps(out, indent=1))
atomic_write_text(Path(sys.argv[2] + ".md"), markdown_table(ev, None))
print(json.dumps({k: v for k, v in out.items() if k != "methods"}), list(ev.methods))
