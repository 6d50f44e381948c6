"""Dump, for one fold (test video V), the SVR feature provider's validation-model features of the
training videos and of the validation video, with their labels, to /tmp/svr19/feat_{loc}_{V}.npz.
The test video is not loaded. Usage: python features.py svr-triplet|svr-posenet V"""
import sys
import time

import numpy as np

from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.registry import make_localizer
from carttrack.localizers.training import labels_xyuv

name, V = sys.argv[1], int(sys.argv[2])
ds = load_dataset("/work/shared/egocart")
refs = [ds.video(r) for r in ds.labelled_ids if r != V]
loc = make_localizer(name, default_cache_dir(), seed=0)
t0 = time.process_time()
val_feat, feat, train_v, val_v = loc.provider.fit_split(refs)
print(f"{name} fold {V}: provider trained now: {loc.provider.trained}; train {[v.video_id for v in train_v]}, "
      f"validation {val_v.video_id}; {time.process_time() - t0:.0f} CPU s", flush=True)
Xtr = np.concatenate([val_feat(v) for v in train_v])
np.savez(f"/tmp/svr19/feat_{name}_{V}.npz", Xtr=Xtr, Ytr=labels_xyuv(train_v),
         groups=np.concatenate([np.full(len(v), v.video_id) for v in train_v]),
         Xval=val_feat(val_v), Yval=labels_xyuv([val_v]), val_video=val_v.video_id)
print(f"saved, {time.process_time() - t0:.0f} CPU s", flush=True)
