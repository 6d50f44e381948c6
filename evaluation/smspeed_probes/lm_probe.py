# Probe of helper smspeed (2026-12-16), kept for the record of evaluation/results_tracker_speed.md: run at 0459487 (main: LM the only optimiser); its 'default' is LM. Gives the LM and first dogleg rows of the candidates table. usage: lm_probe.py SEQ.pkl VARIANT...
# SEQ.pkl: the speed sequence and its StoreContext, pickled as tracker_speed.py does (/tmp/smspeed/seq.pkl).
"""Smoother LM variants on the speed sequence: CPU s, LM tries (linear solves), objective, error vs labels.
usage: lm_probe.py SEQ.pkl VARIANT...   (variant: name of VARIANTS)"""
import os, re, pickle, sys, tempfile, time
sys.path.insert(0, os.environ.get("CT_ROOT", "/work/wt/smspeed"))
import numpy as np, gtsam
from pathlib import Path
from carttrack.data import load_dataset
from carttrack.trackers import make_tracker
from carttrack.trackers import smoother as sm
meas, ctx = pickle.load(open(sys.argv[1], "rb"))
ds = load_dataset(Path("/work/shared/egocart"))
gt_pos = np.concatenate([ds.video(4).pos_m, ds.video(0).pos_m]); gt_h = np.concatenate([ds.video(4).heading_rad, ds.video(0).heading_rad])
Orig = gtsam.LevenbergMarquardtParams
OrigOpt = gtsam.LevenbergMarquardtOptimizer
V = {
 "default": {},
 "li1e-3": {"setlambdaInitial": 1e-3},
 "li1e-2": {"setlambdaInitial": 1e-2},
 "li1e-1": {"setlambdaInitial": 1e-1},
 "li1": {"setlambdaInitial": 1.0},
 "nielsen": {"setUseFixedLambdaFactor": False},
 "nielsen_li1e-2": {"setUseFixedLambdaFactor": False, "setlambdaInitial": 1e-2},
 "diag": {"setDiagonalDamping": True},
 "diag_li1e-2": {"setDiagonalDamping": True, "setlambdaInitial": 1e-2},
 "lf3": {"setlambdaFactor": 3.0},
 "lf3_li1e-2": {"setlambdaFactor": 3.0, "setlambdaInitial": 1e-2},
 "it5": {"setMaxIterations": 5},
 "it3": {"setMaxIterations": 3},
 "tol1e-3": {"setRelativeErrorTol": 1e-3},
 "dogleg": "dogleg",
 "dl_d10": "dogleg:delta=10", "dl_d100": "dogleg:delta=100", "dl_d0.1": "dogleg:delta=0.1",
 "dl_it5": "dogleg:it=5", "dl_it3": "dogleg:it=3", "dl_rtol1e-3": "dogleg:rtol=1e-3", "dl_d10_it5": "dogleg:delta=10:it=5",
 "nielsen_it5": {"setUseFixedLambdaFactor": False, "setMaxIterations": 5},
 "nielsen_it3": {"setUseFixedLambdaFactor": False, "setMaxIterations": 3},
 "nielsen_diag": {"setUseFixedLambdaFactor": False, "setDiagonalDamping": True},
 "nielsen_li1e-3": {"setUseFixedLambdaFactor": False, "setlambdaInitial": 1e-3},
}
stats = {"tries": 0, "calls": 0, "iters": 0}
def run_variant(name):
    kw = V[name]
    if isinstance(kw, str) and kw.startswith("dogleg"):
        opts = dict(x.split("=") for x in kw.split(":")[1:])
        class Opt:
            def __init__(self, g, v, p):
                dp = gtsam.DoglegParams(); dp.setMaxIterations(p.getMaxIterations()); dp.setRelativeErrorTol(p.getRelativeErrorTol())
                dp.setAbsoluteErrorTol(p.getAbsoluteErrorTol()); dp.setOrdering(sm.elimination_ordering(g.size() and v.size()))
                if "delta" in opts: dp.setDeltaInitial(float(opts["delta"]))
                if "it" in opts: dp.setMaxIterations(int(opts["it"]))
                if "rtol" in opts: dp.setRelativeErrorTol(float(opts["rtol"]))
                self.o = gtsam.DoglegOptimizer(g, v, dp)
            def optimize(self):
                c0 = time.process_time(); r = self.o.optimize(); stats["calls"] += 1; stats["iters"] += self.o.iterations(); stats.setdefault("per", []).append(f"{self.o.iterations()}/{time.process_time()-c0:.2f}"); return r
        sm.gtsam.LevenbergMarquardtOptimizer = Opt
        sm.gtsam.LevenbergMarquardtParams = Orig
    else:
        class Opt:
            def __init__(self, g, v, p):
                for k, val in kw.items(): getattr(p, k)(val)
                p.setVerbosityLM("SUMMARY")
                self.o = OrigOpt(g, v, p)
            def optimize(self):
                c0 = time.process_time(); r = self.o.optimize(); stats["calls"] += 1; stats["iters"] += self.o.iterations(); stats.setdefault("per", []).append(f"{self.o.iterations()}/{time.process_time()-c0:.2f}"); return r
        sm.gtsam.LevenbergMarquardtOptimizer = Opt
    tr = make_tracker("smoother", ctx)
    sys.stdout.flush(); fd = os.dup(1); tmp = tempfile.TemporaryFile(mode="w+"); os.dup2(tmp.fileno(), 1)
    try:
        c0 = time.process_time(); t = tr.track(meas); c = time.process_time() - c0
    finally:
        os.dup2(fd, 1); os.close(fd)
    tmp.seek(0); lines = tmp.read().splitlines()
    stats["tries"] = sum(1 for ln in lines if re.match(r"\s*\d+\s+[-0-9.e+]+\s", ln))
    return t, c
ref = None
for name in sys.argv[2:]:
    stats.update(tries=0, calls=0, iters=0, per=[])
    t, c = run_variant(name)
    err = np.linalg.norm(t.pos_m - gt_pos, axis=1); eh = np.degrees(np.abs((t.heading_rad - gt_h + np.pi) % (2*np.pi) - np.pi))
    if ref is None: ref = t.pos_m
    print(f"{name:16s} cpu {c:6.2f} s calls {stats['calls']} tries {stats['tries']} iters {stats['iters']} rounds {t.extra['rounds']} obj {t.extra['objective']:.2f} "
          f"objs {' '.join(f'{k}={v:.1f}' for k, v in t.extra['objectives'].items())} start {t.extra['start']} "
          f"pos {err.mean():.4f} v4 {err[:3135].mean():.4f} v0 {err[3135:].mean():.4f} ori {eh.mean():.3f} dmax {np.abs(t.pos_m-ref).max():.2e}", flush=True)
    print("   per call (iterations/cpu s):", " ".join(stats["per"]), flush=True)
