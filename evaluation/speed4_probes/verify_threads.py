# probe of the speed4 reading (results_speed.md, 2026-12-16 14:05-15:00 UTC); paths as used then
"""Verification of K=10 candidates: VERIFY_THREADS 1/2 x cv2.setNumThreads default/1; wall + CPU, same frames."""
import os, sys, time
from pathlib import Path
import numpy as np, cv2
from carttrack.data import load_dataset
import carttrack.geometry.verification as ver_mod
from carttrack.geometry.local_features import LocalFeatureSet
from carttrack.geometry.service import GeometricVerification
from carttrack.geometry.verification import Verifier
from carttrack.localizers.registry import make_localizer
from carttrack.measurement import Measurements
from carttrack.protocol import reference_for
cache = Path.home() / ".cache/carttrack"
ds = load_dataset("/work/shared/egocart")
video, refs = ds.video(4), reference_for(ds, 4)
n = int(sys.argv[1]) if len(sys.argv) > 1 else 150
geo = GeometricVerification(cache_dir=cache)
m = make_localizer("cnn", cache, k=10).fit(refs).localize(video)
meas = Measurements(m.names[:n], m.t_s[:n], m.pos_m[:n], m.heading_rad[:n], m.score[:n], m.valid[:n], None, m.ref_index[:n], m.source)
cam = geo.camera(refs)
qf = geo.store.video_features(video)
q = LocalFeatureSet(qf.names[:n], qf.offsets[:n + 1], qf.keypoints_px, qf.descriptors)
rf = geo.store.videos_features(refs)
default = cv2.getNumThreads()
print("cv2 threads default", default, "load", os.getloadavg(), flush=True)
ref = None; res = {}
for rnd in range(3):
    for vt, ct in ((1, default), (2, default), (1, 1), (2, 1)):
        ver_mod.VERIFY_THREADS = vt
        cv2.setNumThreads(ct)
        ver = Verifier(geo.cfg.verify, cam, None, geo.store.extractor.params)
        c0, t0 = time.process_time(), time.perf_counter()
        tab = ver.pair_table(meas, q, rf)
        c1, t1 = time.process_time(), time.perf_counter()
        arrs = [getattr(tab, f) for f in tab.FIELDS]
        same = ref is None or all(np.array_equal(a, b) for a, b in zip(arrs, ref))
        ref = ref or arrs
        res.setdefault((vt, ct), []).append(((t1 - t0) / n * 1e3, (c1 - c0) / n * 1e3))
        print(rnd, f"py {vt} cv {ct}: wall {(t1-t0)/n*1e3:.1f} ms/frame CPU {(c1-c0)/n*1e3:.1f} ms/frame same {same} match {ver.timing['match_s']/n*1e3:.1f} geom {ver.timing['geometry_s']/n*1e3:.1f}", flush=True)
cv2.setNumThreads(default)
print("load", os.getloadavg())
for k, v_ in res.items():
    print(k, "median wall ms", round(sorted(x[0] for x in v_)[1], 1), "median CPU ms", round(sorted(x[1] for x in v_)[1], 1))
