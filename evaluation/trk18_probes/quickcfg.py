# usage: quickcfg.py ROOT TRACKERS OUT.npz CONFIG.toml : the odometry sequence with a config file
import pickle, sys, time, dataclasses
sys.path.insert(0, sys.argv[1])
import numpy as np
import carttrack
assert carttrack.__file__.startswith(sys.argv[1]), carttrack.__file__
from carttrack.trackers import make_tracker
meas, ctx = pickle.load(open("/tmp/trk18/seq_odo.pkl", "rb"))
ctx = dataclasses.replace(ctx, config_path=__import__("pathlib").Path(sys.argv[4]))
out = {}
for name in sys.argv[2].split(","):
    tr = make_tracker(name, ctx)
    c0 = time.process_time(); traj = tr.track(meas); print(name, f"{time.process_time() - c0:.3f} s", traj.extra.get("start"))
    out[name + "/pos_m"], out[name + "/heading_rad"], out[name + "/cov"] = traj.pos_m, traj.heading_rad, traj.cov
np.savez(sys.argv[3], **out)
