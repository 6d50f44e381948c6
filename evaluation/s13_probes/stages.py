"""Wall and CPU seconds per stage of one `carttrack run` (everything on by default):
wraps the run's stage functions with timers, runs the CLI, prints a table.
usage: python stages.py CACHE_DIR VIDEO [run options...]"""
import functools
import sys
import time

T0w, T0c = time.perf_counter(), time.process_time()
from carttrack import cli, uncertainty  # noqa: E402
from carttrack.geometry import local_features, verification, odometry  # noqa: E402
from carttrack.trackers import smoother  # noqa: E402
from carttrack import run as runmod  # noqa: E402

rows = []
depth = [0]


def timed(owner, name, label):
    f = getattr(owner, name)

    @functools.wraps(f)
    def g(*a, **kw):
        depth[0] += 1
        w, c = time.perf_counter(), time.process_time()
        try:
            return f(*a, **kw)
        finally:
            depth[0] -= 1
            rows.append((label, depth[0], time.perf_counter() - w, time.process_time() - c))
    setattr(owner, name, g)


timed(runmod, "search", "search (CNN features of the query + retrieval)")
timed(local_features.LocalFeatureStore, "video_features", "local features of one video (load or SIFT)")
timed(verification.Verifier, "verify", "verification of a video's candidates")
timed(odometry.VisualOdometry, "estimate", "visual odometry of a video")
timed(runmod, "store_context", "store context (calibration pairs)")
timed(smoother.SmootherTracker, "track", "smoother track")
timed(uncertainty, "calibrate_trajectory", "covariance calibration")
import carttrack.localizers.retrieval as retr  # noqa: E402
for cls in [getattr(retr, n) for n in dir(retr) if n.endswith("Localizer") and isinstance(getattr(retr, n), type)]:
    if "fit" in cls.__dict__:
        timed(cls, "fit", f"{cls.__name__}.fit (reference features, index)")
print(f"imports: wall {time.perf_counter() - T0w:.2f} s, cpu {time.process_time() - T0c:.2f} s", flush=True)
cache, video, *rest = sys.argv[1:]
w, c = time.perf_counter(), time.process_time()
rc = cli.main(["run", video, "--cache", cache, "--no-plot", "--no-progress", "--out", cache + "/t.csv"] + rest)
W, C = time.perf_counter() - w, time.process_time() - c
print(f"{'stage':60s} {'wall s':>8s} {'cpu s':>8s} {'cores':>6s}")
for label, d, ws, cs in rows:
    print(f"{'  ' * d + label:60s} {ws:8.2f} {cs:8.2f} {cs / max(ws, 1e-9):6.2f}")
print(f"{'main() total':60s} {W:8.2f} {C:8.2f} {C / W:6.2f}  rc={rc}")
