# one video as `carttrack run` tracks it by default (cnn, K 10, odometry on, verification off), pickled with its StoreContext
import pickle, sys
from dataclasses import replace
from pathlib import Path
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.registry import make_localizer
from carttrack.protocol import make_odometry, reference_for, store_context
ds = load_dataset(Path("/work/shared/egocart")); cache = default_cache_dir()
for v in map(int, sys.argv[1].split(",")):
    refs = reference_for(ds, v)
    meas = make_localizer("cnn", cache, k=10).fit(refs).localize(ds.video(v))
    vo = make_odometry(cache)
    meas = replace(meas, odometry=vo.estimate(ds.video(v), refs))
    ctx = store_context("cnn", refs, cache, 10, 0, odometry=vo)
    Path(f"/tmp/trk18/v{v}.pkl").write_bytes(pickle.dumps((meas, ctx)))
    print(v, len(meas), flush=True)
