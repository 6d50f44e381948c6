# Probe of helper smspeed (2026-12-16), kept for the record of evaluation/results_tracker_speed.md: run at 2be4b2f (dogleg, tolerance 1e-4 default): dogleg's warm-started radius and relative tolerance 1e-3. usage: dl_probe.py SEQ.pkl
# SEQ.pkl: the speed sequence and its StoreContext, pickled as tracker_speed.py does (/tmp/smspeed/seq.pkl).
"""Dogleg variants on the speed sequence: iterations per call, objective, error vs labels."""
import pickle, sys, time
sys.path.insert(0, "/work/wt/smspeed")
import numpy as np, gtsam
from pathlib import Path
from carttrack.data import load_dataset
from carttrack.trackers import make_tracker
from carttrack.trackers import smoother as sm
meas, ctx = pickle.load(open(sys.argv[1], "rb"))
ds = load_dataset(Path("/work/shared/egocart"))
gt_pos = np.concatenate([ds.video(4).pos_m, ds.video(0).pos_m]); gt_h = np.concatenate([ds.video(4).heading_rad, ds.video(0).heading_rad])
orig = sm.optimizer_params
st = {}
def run(name, warm=False, rtol=None, delta=None):
    st.update(per=[], last=None)
    class Opt:
        def __init__(self, g, v, p):
            if rtol: p.setRelativeErrorTol(rtol)
            if delta: p.setDeltaInitial(delta)
            if warm and st["last"] is not None: p.setDeltaInitial(st["last"])
            self.o = gtsam.DoglegOptimizer(g, v, p)
        def optimize(self):
            r = self.o.optimize(); st["per"].append(self.o.iterations()); st["last"] = self.o.getDelta(); return r
    def params(sc, ordering):
        cls, p = orig(sc, ordering)
        return Opt, p
    sm.optimizer_params = params
    tr = make_tracker("smoother", ctx)
    c0 = time.process_time(); t = tr.track(meas); c = time.process_time() - c0
    err = np.linalg.norm(t.pos_m - gt_pos, axis=1); eh = np.degrees(np.abs((t.heading_rad - gt_h + np.pi) % (2*np.pi) - np.pi))
    print(f"{name:12s} cpu {c:5.2f} iters {sum(st['per'])} {st['per']} obj {t.extra['objective']:.1f} "
          f"objs {' '.join(f'{k}={v:.1f}' for k, v in t.extra['objectives'].items())} start {t.extra['start']} pos {err.mean():.4f} ori {eh.mean():.3f}", flush=True)
run("dogleg")
run("warm", warm=True)
run("rtol1e-3", rtol=1e-3)
