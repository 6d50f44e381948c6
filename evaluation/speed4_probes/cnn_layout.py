# probe of the speed4 reading (results_speed.md, 2026-12-16 14:05-15:00 UTC); paths as used then
"""1 ORT session x 2 intra-op threads vs 2 sessions x 1 thread on alternating batches (2 Python threads)."""
import sys, time, os, threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
import numpy as np
from carttrack.data import load_dataset
from carttrack.features import EfficientNetLite0, read_image_rgb
from carttrack.inference import make_session, model_key, run_session

cache = Path.home() / ".cache/carttrack"
ds = load_dataset("/work/shared/egocart")
v = ds.video(4)
N = int(sys.argv[1]) if len(sys.argv) > 1 else 256
frames = np.stack([read_image_rgb(p, n) for p, n in zip(v.image_paths[:N], v.names[:N])])
base = EfficientNetLite0(cache_dir=cache)
model = cache / "models" / "onnx" / f"{base.name}-{model_key(base.params)}.onnx"
s2 = make_session(model, 2)
s1a, s1b = make_session(model, 1), make_session(model, 1)

def one_session(bs):
    return np.concatenate([run_session(s2, frames[i:i + bs]) for i in range(0, N, bs)])

def two_sessions(bs):
    starts = list(range(0, N, bs))
    with ThreadPoolExecutor(2) as pool:
        futs = [pool.submit(run_session, (s1a, s1b)[k % 2], frames[s:s + bs]) for k, s in enumerate(starts)]
        return np.concatenate([f.result() for f in futs])

# sessions are not safe to call concurrently? ORT InferenceSession.run is thread-safe, but give each thread its own
def two_sessions_tl(bs, shared=False):
    starts = list(range(0, N, bs))
    out = [None] * len(starts)
    def worker(par):
        s = s1a if shared else (s1a, s1b)[par]
        for k in range(par, len(starts), 2):
            out[k] = run_session(s, frames[starts[k]:starts[k] + bs])
    ts = [threading.Thread(target=worker, args=(p,)) for p in (0, 1)]
    [t.start() for t in ts]; [t.join() for t in ts]
    return np.concatenate(out)

ref = {}
res = {}
for rnd in range(3):
    for name, fn in (("1 session x 2 threads", one_session), ("2 sessions x 1 thread", two_sessions_tl), ("1 session x 1 thread, 2 callers", lambda bs: two_sessions_tl(bs, True)), ("1 session x 1 thread, 1 caller", lambda bs: np.concatenate([run_session(s1a, frames[i:i + bs]) for i in range(0, N, bs)]))):
        for bs in (1, 8):
            c0, t0 = time.process_time(), time.perf_counter()
            out = fn(bs)
            c1, t1 = time.process_time(), time.perf_counter()
            res.setdefault((name, bs), []).append((N / (t1 - t0), (c1 - c0) / N * 1e3))
            ref.setdefault(bs, out)
            d = float(np.max(np.abs(out - ref[bs])))
            print(rnd, name, bs, f"{N/(t1-t0):.0f} img/s  {(c1-c0)/N*1e3:.2f} CPU ms/img  maxdiff-vs-first {d:.3g} bitwise {np.array_equal(out, ref[bs])}", flush=True)
print(os.getloadavg())
for k, v_ in res.items():
    w = sorted(x[0] for x in v_); c = sorted(x[1] for x in v_)
    print(k, "median img/s", round(w[1]), "median CPU ms", round(c[1], 2))
