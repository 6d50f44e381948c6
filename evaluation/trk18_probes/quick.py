# usage: quick.py ROOT TRACKERS OUT.npz [repeats]
import pickle, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
import carttrack
assert carttrack.__file__.startswith(sys.argv[1]), carttrack.__file__
from carttrack.trackers import make_tracker
meas, ctx = pickle.load(open(__import__("os").environ.get("SEQ", "/tmp/trk18/seq.pkl"), "rb"))
out = {}
reps = int(sys.argv[4]) if len(sys.argv) > 4 else 1
for name in sys.argv[2].split(","):
    ts = []
    for r in range(reps):
        tr = make_tracker(name, ctx)
        c0 = time.process_time()
        traj = tr.track(meas)
        ts.append(time.process_time() - c0)
    print(name, traj.extra.get("start"), traj.extra.get("dropped_after_round"), "cpu s", " ".join(f"{t:.3f}" for t in ts), f"-> {len(meas)/min(ts):.0f} frames/s (best)", flush=True)
    out[name + "/pos_m"], out[name + "/heading_rad"], out[name + "/cov"] = traj.pos_m, traj.heading_rad, traj.cov
np.savez(sys.argv[3], **out)
