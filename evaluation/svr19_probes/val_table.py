"""Print the validation-MSE table (gamma rows x C columns, standardised units) that the new selection
stored for one fold and localizer (from the measurement cache's fit record). Usage: val_table.py NAME V"""
import json
import sys

from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import FoldLocalizer, lovo_folds

name, V = sys.argv[1], int(sys.argv[2])
ds = load_dataset("/work/shared/egocart")
test, refs = next(lovo_folds(ds, [V]))
f = FoldLocalizer(default_cache_dir(), 10, 0, persist=True)
rep = json.loads(f._paths(name, f._new(name), test, refs)["info"].read_text())["report"]
tab = rep["val_mse"]
for j, t in enumerate("xyuv"):
    print(f"{name} fold {V}, target {t} (chosen C={rep[t]['C']:g}, gamma={rep[t]['gamma']:g}); rows gamma, columns C "
          + " ".join(f"{c:g}" for c in tab["C"]))
    for g, row in zip(tab["gamma"], tab["mse"][j]):
        print(f"  {g:>6g}: " + " ".join(f"{v:.4f}" for v in row))
