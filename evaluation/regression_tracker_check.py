"""Trackers on one fold's cached regression measurements, with other covariances.

    nice python evaluation/regression_tracker_check.py --data /work/shared/egocart \
        --localizer posenet --video 0 [--option finetune_from=15 ...] \
        [--covs mcd,full,decorrelated,oracle] [--trackers pf,smoother,pf-nomap] [--odometry]

Reads (or computes) the fold's measurements through the localizer benchmark's
measurement cache (``FoldLocalizer(persist=True)``), replaces their constant covariance
(``mcd``: as stored; ``full`` / ``decorrelated``: :func:`carttrack.localizers.training.calibrate_cov`
of the **test** video's residuals, a diagnosis, not a calibration; ``oracle``: their
sample covariance) and runs the trackers with their config defaults (no calibration
pairs). ``pf-nomap``: the particle filter with the store-map prior off. Prints one line
per (covariance, tracker). Used for evaluation/results_posenet.md (item 4).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.training import calibrate_cov, residuals
from carttrack.metrics import frame_errors
from carttrack.protocol import FoldLocalizer, lovo_folds, make_odometry, store_context
from carttrack.trackers import make_tracker

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--localizer", default="posenet")
    ap.add_argument("--video", type=int, default=0)
    ap.add_argument("--option", action="append", default=[], metavar="KEY=JSON")
    ap.add_argument("--covs", default="mcd,full,decorrelated,oracle")
    ap.add_argument("--trackers", default="pf,pf-nomap,smoother")
    ap.add_argument("--odometry", action="store_true")
    ap.add_argument("--cache", type=Path, default=None)
    a = ap.parse_args(argv)
    opts = {}
    for o in a.option:
        k, sep, v = o.partition("=")
        if not sep:
            ap.error(f"--option {o!r}: expected KEY=VALUE")
        opts[k] = json.loads(v)
    cache = a.cache or default_cache_dir()
    ds = load_dataset(a.data)
    (video, refs), = list(lovo_folds(ds, [a.video]))
    m0 = next(iter(FoldLocalizer(cache, 10, 0, persist=True, **opts).localize_all(a.localizer, video, refs).values())
              ).measurements
    pe, oe = frame_errors(m0.best(), video)
    res = residuals(m0.pos_m[:, 0], m0.heading_rad[:, 0], video)
    print(f"{a.localizer} fold {a.video}: raw {pe.mean():.2f} m {oe.mean():.1f} deg", flush=True)
    vo = make_odometry(cache) if a.odometry else None
    vq = vo.estimate(video, refs) if vo is not None else None
    ctx = store_context(a.localizer, refs, cache, 10, 0, calibrate=False, odometry=vo)
    pf_toml = (HERE.parent / "configs" / "pf.toml").read_text()
    nomap = Path(tempfile.mkdtemp()) / "pf_nomap.toml"
    nomap.write_text(pf_toml.replace("enabled = true   # use the map prior at all", "enabled = false"))
    for var in a.covs.split(","):
        if var == "mcd":
            cov = m0.cov
        elif var in ("full", "decorrelated"):
            cov = np.broadcast_to(calibrate_cov(res, method=var), m0.cov.shape).copy()
        elif var == "oracle":
            cov = np.broadcast_to(np.cov(res.T), m0.cov.shape).copy()
        else:
            ap.error(f"unknown covariance {var!r}")
        m = replace(m0, cov=cov, odometry=vq)
        for tr in a.trackers.split(","):
            t0 = time.perf_counter()
            c = replace(ctx)
            if tr == "pf-nomap":
                c.config_path = nomap
            traj = make_tracker("pf" if tr == "pf-nomap" else tr, c).track(m)
            p, o = frame_errors(traj, video)
            sig = np.sqrt(np.diag(cov[0, 0]))
            print(f"  cov {var:>12} (sigma {sig[0]:.2f}/{sig[1]:.2f} m) {tr:>8}: {p.mean():.2f} m "
                  f"(median {np.median(p):.2f}) {o.mean():.1f} deg [{time.perf_counter() - t0:.0f} s]", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
