import cProfile, pickle, pstats, sys, time
sys.path.insert(0, "/work/main")
from pathlib import Path
from carttrack.benchmarking import speed_sequence
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import store_context
from carttrack.trackers import make_tracker
p = Path("/tmp/s13/seq.pkl")
if not p.exists():
    ds = load_dataset(Path("/work/shared/egocart"))
    cache = default_cache_dir()
    meas = speed_sequence(ds, cache, 10)
    ctx = store_context("cnn", [ds.video(v) for v in ds.labelled_ids], cache, 10, 0)
    p.write_bytes(pickle.dumps((meas, ctx)))
meas, ctx = pickle.loads(p.read_bytes())
name = sys.argv[1]
tr = make_tracker(name, ctx)
for r in range(3):
    c = time.process_time(); tr.track(meas); c = time.process_time() - c
    print(name, "cpu s", round(c, 3), "fps", round(len(meas) / c))
if len(sys.argv) > 2:
    pr = cProfile.Profile(); pr.enable(); tr.track(meas); pr.disable()
    pstats.Stats(pr).sort_stats("tottime").print_stats(25)
