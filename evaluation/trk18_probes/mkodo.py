# the speed sequence with a plausible synthetic odometry: label steps (videos 4 then 0) plus noise, 10 % missing
import pickle, numpy as np
from dataclasses import replace
from pathlib import Path
from carttrack.data import load_dataset
from carttrack.odometry import Odometry
from carttrack.angles import wrap_rad
meas, ctx = pickle.load(open("/tmp/trk18/seq.pkl", "rb"))
ds = load_dataset(Path("/work/shared/egocart"))
pos = np.concatenate([ds.video(v).pos_m for v in (4, 0)]); h = np.concatenate([ds.video(v).heading_rad for v in (4, 0)])
n = len(meas); assert len(pos) == n
rng = np.random.default_rng(7)
d = np.diff(pos, axis=0); c, s = np.cos(h[:-1]), np.sin(h[:-1])
fwd, left = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
dth = np.r_[np.nan, wrap_rad(np.diff(h)) + rng.normal(0, 0.02, n - 1)]
dpos = np.r_[[[np.nan, np.nan]], np.column_stack([fwd, left]) + rng.normal(0, 0.05, (n - 1, 2))]
miss = np.r_[True, rng.random(n - 1) < 0.1]
dth[miss] = np.nan; dpos[miss] = np.nan
dirr = np.where(miss, np.nan, np.arctan2(dpos[:, 1], dpos[:, 0]))
od = Odometry(dth, np.where(miss, np.nan, 0.02), dpos, np.where(miss, np.nan, 0.06), dirr, np.where(miss, np.nan, 0.1), "visual")
Path("/tmp/trk18/seq_odo.pkl").write_bytes(pickle.dumps((replace(meas, odometry=od), ctx)))
print("ok", np.isfinite(dth).mean())
