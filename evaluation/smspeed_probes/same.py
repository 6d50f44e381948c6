# Probe of helper smspeed (2026-12-16), kept for the record of evaluation/results_tracker_speed.md: the smoother's outputs on the speed sequence from checkout argv[1] with an optional smoother.toml (argv[3]): showed lm + 1e-4 == main bit for bit.
# SEQ.pkl: the speed sequence and its StoreContext, pickled as tracker_speed.py does (/tmp/smspeed/seq.pkl).
"""Smoother on the speed sequence from checkout ROOT with an optional smoother.toml; saves pos/heading/cov."""
import pickle, sys, dataclasses
sys.path.insert(0, sys.argv[1])
import numpy as np
from pathlib import Path
from carttrack.trackers import make_tracker
meas, ctx = pickle.load(open("/tmp/smspeed/seq.pkl", "rb"))
if len(sys.argv) > 3:
    ctx = dataclasses.replace(ctx, config_path=Path(sys.argv[3]))
t = make_tracker("smoother", ctx).track(meas)
np.savez(sys.argv[2], pos=t.pos_m, h=t.heading_rad, cov=t.cov)
