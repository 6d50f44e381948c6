# probe of the speed4 reading (results_speed.md, 2026-12-16 14:05-15:00 UTC); paths as used then
"""SIFT extraction: Python threads x cv2.setNumThreads, wall and CPU, same images (video 4)."""
import sys, time, os
import numpy as np, cv2
from carttrack.data import load_dataset
from carttrack.geometry.local_features import SiftExtractor

ds = load_dataset("/work/shared/egocart")
v = ds.video(4)
N = int(sys.argv[1]) if len(sys.argv) > 1 else 150
paths, names = v.image_paths[:N], v.names[:N]
print("cv2", cv2.__version__, "default threads", cv2.getNumThreads(), "load", os.getloadavg(), flush=True)
default = cv2.getNumThreads()
ref = None
res = {}
for rnd in range(3):
    for py_threads, cv_threads in ((1, default), (2, default), (1, 1), (2, 1)):
        cv2.setNumThreads(cv_threads)
        ex = SiftExtractor()
        c0, t0 = time.process_time(), time.perf_counter()
        fs = ex.extract(paths, names, threads=py_threads)
        c1, t1 = time.process_time(), time.perf_counter()
        same = ref is None or (np.array_equal(fs.descriptors, ref.descriptors) and np.array_equal(fs.keypoints_px, ref.keypoints_px))
        ref = ref or fs
        res.setdefault((py_threads, cv_threads), []).append(((t1 - t0) / N * 1e3, (c1 - c0) / N * 1e3))
        print(rnd, f"py {py_threads} cv {cv_threads}: wall {(t1-t0)/N*1e3:.1f} ms/img CPU {(c1-c0)/N*1e3:.1f} ms/img same {same}", flush=True)
cv2.setNumThreads(default)
print("load", os.getloadavg())
for k, v_ in res.items():
    print(k, "median wall ms", round(sorted(x[0] for x in v_)[1], 1), "median CPU ms", round(sorted(x[1] for x in v_)[1], 1))
