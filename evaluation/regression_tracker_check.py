"""Trackers on folds' cached regression measurements, with other covariances.

    nice python evaluation/regression_tracker_check.py --data /work/shared/egocart \
        --localizer posenet --videos 0,1,2,4,6 [--option finetune_from=15 ...] \
        [--covs mcd,full,decorrelated,oracle] [--trackers pf,smoother,pf-nomap] [--odometry] \
        [--out errors.json]

Reads (or computes) the fold's measurements through the localizer benchmark's
measurement cache (``FoldLocalizer(persist=True)``), replaces their constant covariance
(``mcd``: as stored, per frame with the localizer's default ``cov_scale``; ``full`` / ``decorrelated``: :func:`carttrack.localizers.training.calibrate_cov`
of the **test** video's residuals, a diagnosis, not a calibration; ``oracle``: their
sample covariance) and runs the trackers with their config defaults (no calibration
pairs). ``pf-nomap``: the particle filter with the store-map prior off. Prints one line
per (fold, covariance, tracker), then the frames of every fold pooled; ``--out`` writes the
per-fold sums (frames, sum of position and orientation errors) as JSON, so folds run by
separate invocations (other localizer options) pool exactly. Used for
evaluation/results_posenet.md (item 4).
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

from carttrack.cache import atomic_write_text, default_cache_dir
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
    ap.add_argument("--video", type=int, default=None, help="one test video (same as --videos N)")
    ap.add_argument("--videos", default=None, help="comma-separated test videos (default: 0)")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=JSON")
    ap.add_argument("--covs", default="mcd,full,decorrelated,oracle")
    ap.add_argument("--trackers", default="pf,pf-nomap,smoother")
    ap.add_argument("--odometry", action="store_true")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None, help="JSON of the per-fold error sums")
    a = ap.parse_args(argv)
    if a.video is not None and a.videos is not None:
        ap.error("give --video or --videos, not both")
    try:
        videos = [a.video] if a.video is not None else [int(v) for v in (a.videos or "0").split(",") if v.strip()]
    except ValueError:
        ap.error(f"--videos {a.videos!r}: expected comma-separated video ids")
    opts = {}
    for o in a.option:
        k, sep, v = o.partition("=")
        if not sep:
            ap.error(f"--option {o!r}: expected KEY=VALUE")
        opts[k] = json.loads(v)
    cache = a.cache or default_cache_dir()
    ds = load_dataset(a.data)
    bad = [v for v in videos if v not in ds.labelled_ids]
    if bad:
        ap.error(f"--videos: {bad} not labelled videos of {a.data} (labelled: {list(ds.labelled_ids)})")
    covs, trackers = a.covs.split(","), a.trackers.split(",")
    unknown = [c for c in covs if c not in ("mcd", "full", "decorrelated", "oracle")]
    if unknown:
        ap.error(f"unknown covariance(s) {unknown}")
    pf_toml = (HERE.parent / "configs" / "pf.toml").read_text()
    nomap = Path(tempfile.mkdtemp()) / "pf_nomap.toml"
    nomap.write_text(pf_toml.replace("enabled = true   # use the map prior at all", "enabled = false"))
    vo = make_odometry(cache) if a.odometry else None
    folds = FoldLocalizer(cache, 10, 0, persist=True, **opts)
    sums: dict[str, dict] = {}   # "raw" or "cov/tracker" -> {video: [frames, sum pe m, sum oe deg]}

    def add(key: str, vid: int, p: np.ndarray, o: np.ndarray) -> None:
        sums.setdefault(key, {})[str(vid)] = [int(len(p)), float(p.sum()), float(o.sum())]

    for video, refs in lovo_folds(ds, videos):
        m0 = next(iter(folds.localize_all(a.localizer, video, refs).values())).measurements
        pe, oe = frame_errors(m0.best(), video)
        add("raw", video.video_id, pe, oe)
        res = residuals(m0.pos_m[:, 0], m0.heading_rad[:, 0], video)
        print(f"{a.localizer} fold {video.video_id}: raw {pe.mean():.2f} m {oe.mean():.1f} deg", flush=True)
        vq = vo.estimate(video, refs) if vo is not None else None
        ctx = store_context(a.localizer, refs, cache, 10, 0, calibrate=False, odometry=vo)
        for var in covs:
            if var == "mcd":
                cov = m0.cov
            elif var in ("full", "decorrelated"):
                cov = np.broadcast_to(calibrate_cov(res, method=var), m0.cov.shape).copy()
            else:  # oracle
                cov = np.broadcast_to(np.cov(res.T), m0.cov.shape).copy()
            m = replace(m0, cov=cov, odometry=vq)
            for tr in trackers:
                t0 = time.perf_counter()
                c = replace(ctx)
                if tr == "pf-nomap":
                    c.config_path = nomap
                traj = make_tracker("pf" if tr == "pf-nomap" else tr, c).track(m)
                p, o = frame_errors(traj, video)
                add(f"{var}/{tr}", video.video_id, p, o)
                sig = np.median(np.sqrt(np.diagonal(cov[:, 0], axis1=1, axis2=2)), axis=0)  # per-frame: the median
                print(f"  cov {var:>12} (sigma {sig[0]:.2f}/{sig[1]:.2f} m) {tr:>8}: {p.mean():.2f} m "
                      f"(median {np.median(p):.2f}) {o.mean():.1f} deg [{time.perf_counter() - t0:.0f} s]", flush=True)
    print(f"pooled over test videos {videos}:")
    for key, per in sums.items():
        n, sp, so = (sum(r[i] for r in per.values()) for i in range(3))
        print(f"  {key:>22}: {sp / n:.2f} m {so / n:.1f} deg ({n} frames)")
    if a.out is not None:
        atomic_write_text(a.out, json.dumps({"localizer": a.localizer, "options": opts, "odometry": a.odometry,
                                             "sums": sums}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
