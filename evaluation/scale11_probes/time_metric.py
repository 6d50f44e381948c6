"""Time of the visual odometry per frame pair, metric step on vs off, in one process (local features in
memory, the camera and calibration from the cache; the steps recomputed, not read back):
    nice -n 10 python evaluation/scale11_probes/time_metric.py VIDEO [ROUNDS]"""
import sys
import time
from dataclasses import replace

from carttrack.cache import default_cache_dir
from carttrack.config import OdometryConfig
from carttrack.data import load_dataset
from carttrack.geometry.odometry import VisualOdometry

ds = load_dataset('/work/shared/egocart')
q = int(sys.argv[1])
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 2
v = ds.video(q)
refs = [ds.video(i) for i in ds.labelled_ids if i != q]
on = VisualOdometry(OdometryConfig(), default_cache_dir())
off = VisualOdometry(replace(OdometryConfig(), odometry=replace(OdometryConfig().odometry, metric_step=False)),
                     default_cache_dir(), store=on.store)
fs = on.store.video_features(v)
for vo in (on, off):
    cam = vo.camera(refs)
    vo.calibration(refs, cam)
times = {"on": [], "off": []}
for _ in range(rounds):
    for name, vo in (("off", off), ("on", on)):
        cam = vo.camera(refs)
        cal = vo.calibration(refs, cam)
        f0 = vo.timing["floor_s"]
        t0 = time.perf_counter()
        vo._compute_steps(v, fs, cam, cal)
        el = time.perf_counter() - t0
        times[name].append((1000 * el / (len(v) - 1), 1000 * (vo.timing["floor_s"] - f0) / (len(v) - 1)))
for name, ts in times.items():
    print(f"video {q} metric {name}: " + ", ".join(f"{a:.2f} ms/step (floor fit {b:.2f})" for a, b in ts))
