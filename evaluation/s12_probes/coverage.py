"""The smoother's output covariance on a regressor (odometry on, no calibration, as `run` for a regressor):
95 % / 68 % coverage of the position and heading, constant against per-frame measurement covariance."""
import sys
from dataclasses import replace
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import FoldLocalizer, lovo_folds, make_odometry, store_context
from carttrack.trackers import make_tracker
from carttrack.uncertainty import CoverageStats

L = sys.argv[1]; videos = [int(v) for v in sys.argv[2].split(",")]
ds = load_dataset("/work/shared/egocart"); cache = default_cache_dir(); vo = make_odometry(cache)
for S in ("constant", "nn-disagreement"):
    folds = FoldLocalizer(cache, 10, 0, persist=True, cov_scale=S)
    for video, refs in lovo_folds(ds, videos):
        m = next(iter(folds.localize_all(L, video, refs).values())).measurements
        ctx = store_context(L, refs, cache, 10, 0, calibrate=False, odometry=vo)
        traj = make_tracker("smoother", ctx).track(replace(m, odometry=vo.estimate(video, refs)))
        print(f"{L} {S:>15} fold {video.video_id}: {CoverageStats.of(traj, video.pos_m, video.heading_rad).summary()}",
              flush=True)
