"""Screen: triplet embedding with the last stage fine-tuned (cached block-15 inputs, variant 0),
validation model of fold V only; dump its features of the training videos and the validation video."""
import sys, time
import numpy as np
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.features import FeatureStore
from carttrack.localizers.registry import make_localizer
from carttrack.localizers.finetune import StageInputExtractor
from carttrack.localizers.training import labels_xyuv, pick_validation
from carttrack.localizers.triplet import TripletLocalizer

V = int(sys.argv[1]); ft = sys.argv[2] == "ft"; out = sys.argv[3]
extra = dict(a.split("=") for a in sys.argv[4:])
extra = {k: (float(v) if "." in v else int(v)) for k, v in extra.items()}
ds = load_dataset("/work/shared/egocart")
refs = [ds.video(r) for r in ds.labelled_ids if r != V]
cache = default_cache_dir()
base = make_localizer("cnn", cache).store
stage = FeatureStore(StageInputExtractor(block=15, variant=0, cache_dir=cache), cache, False) if ft else None
train_v, val_v = pick_validation(refs, None)
t0 = time.process_time()
loc = TripletLocalizer(base, name="triplet", seed=0, cache_dir=cache, progress=True, stage_store=stage,
                       finetune_last_block=ft, **extra).fit_model(train_v)
print(f"fold {V} ft={ft}: trained {loc.trained}, {time.process_time() - t0:.0f} CPU s; train "
      f"{[v.video_id for v in train_v]} val {val_v.video_id}", flush=True)
np.savez(out, Xtr=np.concatenate([loc.embed(v) for v in train_v]), Ytr=labels_xyuv(train_v),
         groups=np.concatenate([np.full(len(v), v.video_id) for v in train_v]),
         Xval=loc.embed(val_v), Yval=labels_xyuv([val_v]), val_video=val_v.video_id)
print("saved", flush=True)
