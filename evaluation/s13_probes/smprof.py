"""cProfile of the smoother's track inside one `carttrack run` (the run's own measurements
and context). usage: python smprof.py CACHE_DIR VIDEO [run options...]"""
import cProfile
import functools
import pickle
import pstats
import sys

from carttrack import cli
from carttrack.trackers import smoother

orig = smoother.SmootherTracker.track


@functools.wraps(orig)
def track(self, meas):
    pr = cProfile.Profile()
    pr.enable()
    try:
        return orig(self, meas)
    finally:
        pr.disable()
        pstats.Stats(pr).sort_stats("cumulative").print_stats(45)
        with open(sys.argv[1] + "/smoother_input.pkl", "wb") as f:
            pickle.dump(meas, f)


smoother.SmootherTracker.track = track
cache, video, *rest = sys.argv[1:]
sys.exit(cli.main(["run", video, "--cache", cache, "--no-plot", "--no-progress", "--out", cache + "/t.csv"] + rest))
