import pickle
from pathlib import Path
from carttrack.benchmarking import speed_sequence
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import store_context
ds = load_dataset(Path("/work/shared/egocart"))
cache = default_cache_dir()
meas = speed_sequence(ds, cache, 10)
ctx = store_context("cnn", [ds.video(v) for v in ds.labelled_ids], cache, 10, 0)
Path("/tmp/trk18/seq.pkl").write_bytes(pickle.dumps((meas, ctx)))
print(len(meas))
