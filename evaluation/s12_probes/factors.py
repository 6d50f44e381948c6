"""The fitted per-frame covariance factors (disagreement.CueScale) of PoseNet per fold, from the cached models."""
import numpy as np
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.registry import make_localizer

ds = load_dataset("/work/shared/egocart")
for V in (0, 1, 2, 4, 6):
    refs = [ds.video(r) for r in ds.labelled_ids if r != V]
    loc = make_localizer("posenet", default_cache_dir(), seed=0).fit(refs)
    d = loc._per_frame_cov().scale.describe()
    print(f"fold {V} (validation video {loc._split[1].video_id}): sigma x/y {np.sqrt(loc.cov[0, 0]):.2f}/"
          f"{np.sqrt(loc.cov[1, 1]):.2f} m; cue knots {d['cue_m']} m; position factor {d['pos']}; heading {d['head']}",
          flush=True)
