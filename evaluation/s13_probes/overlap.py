"""The query's CNN features and its SIFT: one after the other (as run does) against side by
side (SIFT's pool in a background thread while the CNN runs). Wall / CPU seconds, and
whether the outputs are the same arrays. usage: python overlap.py VIDEO [FRAMES]"""
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.features import EfficientNetLite0
from carttrack.geometry.local_features import SiftExtractor

ds = load_dataset(Path("/work/shared/egocart"))
v = ds.video(int(sys.argv[1]))
n = int(sys.argv[2]) if len(sys.argv) > 2 else len(v)
paths, names = list(v.image_paths[:n]), list(v.names[:n])
cache = default_cache_dir()


def cnn(threads=None, spinning=True):
    ex = EfficientNetLite0(cache_dir=cache, threads=threads)
    if not spinning:
        from carttrack import inference
        orig = inference.make_session
        inference.make_session = lambda m, t, spinning=True: orig(m, t, False)
        try:
            ex.session()
        finally:
            inference.make_session = orig
    else:
        ex.session()
    return ex


def timed(f):
    w, c = time.perf_counter(), time.process_time()
    out = f()
    return out, time.perf_counter() - w, time.process_time() - c


ref = None
for rnd in range(2):
    for mode in ("sequential", "overlap-1thread-blocking", "overlap-2threads-blocking", "overlap-1thread-spinning"):
        if mode == "sequential":
            ex = cnn()
            def f():
                return ex.extract(paths, names), SiftExtractor().extract(paths, names)
        else:
            th = 1 if "1thread" in mode else 2
            ex = cnn(th, spinning="spinning" in mode)
            def f():
                with ThreadPoolExecutor(1) as pool:
                    sift = pool.submit(SiftExtractor().extract, paths, names)
                    g = ex.extract(paths, names)
                    return g, sift.result()
        (g, lf), w, c = timed(f)
        if ref is None:
            ref = (g, lf)
        same = (np.array_equal(g, ref[0]) and np.array_equal(lf.descriptors, ref[1].descriptors)
                and np.array_equal(lf.keypoints_px, ref[1].keypoints_px))
        print(f"round {rnd} {mode:28s} wall {w:6.2f} s  cpu {c:6.2f} s  same {same}", flush=True)
