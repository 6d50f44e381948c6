# Probe of helper smspeed (2026-12-16), kept for the record of evaluation/results_tracker_speed.md: run at 0459487 with 'dogleg' (patched in): the per-round objective of each start. usage: rounds_probe.py SEQ.pkl dogleg|lm
# SEQ.pkl: the speed sequence and its StoreContext, pickled as tracker_speed.py does (/tmp/smspeed/seq.pkl).
"""Per-round objective of each start (speed sequence) with LM (default) or dogleg."""
import pickle, sys
sys.path.insert(0, "/work/wt/smspeed")
import numpy as np, gtsam
from pathlib import Path
from carttrack.data import load_dataset
from carttrack.trackers import make_tracker
from carttrack.trackers import smoother as sm
meas, ctx = pickle.load(open(sys.argv[1], "rb"))
ds = load_dataset(Path("/work/shared/egocart"))
gt_pos = np.concatenate([ds.video(4).pos_m, ds.video(0).pos_m])
OrigOpt = gtsam.LevenbergMarquardtOptimizer
if sys.argv[2] == "dogleg":
    class Opt:
        def __init__(self, g, v, p):
            dp = gtsam.DoglegParams(); dp.setMaxIterations(p.getMaxIterations()); dp.setRelativeErrorTol(1e-4); dp.setAbsoluteErrorTol(1e-4)
            dp.setOrdering(sm.elimination_ordering(v.size())); self.o = gtsam.DoglegOptimizer(g, v, dp)
        def optimize(self): return self.o.optimize()
    sm.gtsam.LevenbergMarquardtOptimizer = Opt
tr = make_tracker("smoother", ctx)
terms = tr.model.prepare(meas)
starts, pf = tr.start(meas, terms)
fac = tr.factors(meas, terms); fac.speeds_from(starts["pf"])
for name, init in starts.items():
    est = init
    print(name, "start obj", round(tr.objective(terms, est, meas.t_s), 1))
    for r in range(6):
        res = tr.smooth(meas, terms, est, 1, fac)
        est = res.est
        err = np.linalg.norm(est[:, :2] - gt_pos, axis=1).mean()
        print(f"  {name} round {r+1}: obj {res.objective:.1f} pos {err:.4f} converged {res.converged}", flush=True)
