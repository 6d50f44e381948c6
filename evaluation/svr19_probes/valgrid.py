"""Validation-video scores of an SVR (C, gamma) grid for one fold, from features.py's dump: per target,
fit on N frames of the training videos (validation-model features, seeded uniform subsample, as the SVR's
grid search draws them), score MSE (standardised units) on the validation video (features of a model that
never saw it). The test video is never loaded. Usage: python valgrid.py NAME V N C,C,.. G,G,.. OUT.json"""
import json
import sys
import time

import numpy as np
from sklearn.metrics.pairwise import rbf_kernel
from sklearn.svm import SVR

from carttrack.localizers.svr import median_sq_dist

name, V, N = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
Cs = [float(c) for c in sys.argv[4].split(",")]
Gs = [float(g) for g in sys.argv[5].split(",")]
z = np.load(f"/tmp/svr19/feat_{name}_{V}.npz")
X, Y, Xv, Yv = z["Xtr"].astype(np.float64), z["Ytr"], z["Xval"].astype(np.float64), z["Yval"]
rng = np.random.default_rng(0)
idx = np.sort(rng.choice(len(X), size=min(N, len(X)), replace=False))
X, Y = X[idx], Y[idx]
g0 = 1.0 / median_sq_dist(X, rng)
mu, sd = Y.mean(0), Y.std(0) + 1e-9
Z, Zv = (Y - mu) / sd, (Yv - mu) / sd
out = {"name": name, "fold": V, "n": len(X), "g0": g0, "val_video": int(z["val_video"]), "scores": []}
for g in Gs:
    K = rbf_kernel(X, X, gamma=g * g0)
    Kv = rbf_kernel(Xv, X, gamma=g * g0)
    for C in Cs:
        t0 = time.process_time()
        row = {"C": C, "gamma": g}
        pred = np.empty_like(Zv)
        for j in range(4):
            eps = (0.1 if j < 2 else 0.05) / sd[j]
            m = SVR(kernel="precomputed", C=C, epsilon=eps, cache_size=500).fit(K, Z[:, j])
            pred[:, j] = m.predict(Kv)
        row["mse"] = ((pred - Zv) ** 2).mean(0).tolist()
        p = pred * sd + mu
        row["pe_mean_m"] = float(np.linalg.norm(p[:, :2] - Yv[:, :2], axis=1).mean())
        h, hv = np.arctan2(p[:, 3], p[:, 2]), np.arctan2(Yv[:, 3], Yv[:, 2])
        row["oe_mean_deg"] = float(np.degrees(np.abs(np.angle(np.exp(1j * (h - hv))))).mean())
        row["cpu_s"] = time.process_time() - t0
        out["scores"].append(row)
        print(f"C={C:g} g={g:g}: mse " + " ".join(f"{v:.3f}" for v in row["mse"]) +
              f" pe {row['pe_mean_m']:.2f} m oe {row['oe_mean_deg']:.1f} deg [{row['cpu_s']:.0f} s]", flush=True)
with open(sys.argv[6], "w") as f:
    json.dump(out, f, indent=1)
