# probe of the speed4 reading (results_speed.md, 2026-12-16 14:05-15:00 UTC); paths as used then
"""EfficientNetLite0.extract (decode + ONNX Runtime) on real frames: the layout before (1 stream, 2 intra-op
threads) vs the new default (2 streams x 1 thread) vs 1 stream x 1 thread; interleaved rounds, wall + CPU."""
import os, sys, time, numpy as np
from pathlib import Path
from carttrack.data import load_dataset
from carttrack.features import EfficientNetLite0
cache = Path.home() / ".cache/carttrack"
v = load_dataset("/work/shared/egocart").video(4)
n, rounds = int(sys.argv[1]), int(sys.argv[2])
p, nm = v.image_paths[:n], v.names[:n]
exs = {"1 stream x 2 threads (before)": EfficientNetLite0(cache_dir=cache, threads=2),
       "2 streams x 1 thread (new default)": EfficientNetLite0(cache_dir=cache),
       "1 stream x 1 thread": EfficientNetLite0(cache_dir=cache, threads=1)}
for ex in exs.values():
    ex.extract(p[:16], nm[:16])
print("load at start", os.getloadavg(), flush=True)
res = {k: [] for k in exs}
ref = None
for r in range(rounds):
    for k, ex in (list(exs.items()) if r % 2 == 0 else list(exs.items())[::-1]):
        c0, t0 = time.process_time(), time.perf_counter()
        f = ex.extract(p, nm)
        w, c = time.perf_counter() - t0, time.process_time() - c0
        ref = f if ref is None else ref
        assert np.array_equal(f, ref)
        res[k].append((n / w, 1e3 * c / n))
        print(r, k, f"{n / w:.0f} img/s, {1e3 * c / n:.2f} CPU ms/img", flush=True)
print("load at end", os.getloadavg())
for k, v_ in res.items():
    print(f"| {k} | {np.median([x[0] for x in v_]):.0f} | {np.median([x[1] for x in v_]):.2f} |")
