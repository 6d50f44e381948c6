#!/usr/bin/env python3
"""The smoother with config variants, side by side, on leave-one-video-out folds of EgoCart.

    nice -n 10 python evaluation/smoother_variants.py --data /work/shared/egocart \
        --variant base= --variant 'nokernel=smoother.robust="none"' [--verify off,on] [--out DIR]

Per fold (test videos 0,1,2,4,6 against the other labelled ones) the ``cnn`` top-10
measurements, optionally geometrically verified, with the query's visual odometry and the
calibration pairs of the reference videos (exactly as
:func:`carttrack.protocol.evaluate_lovo` builds them), then ``smoother`` once per variant:
a variant is ``NAME=SECTION.KEY=VALUE;SECTION.KEY=VALUE`` (TOML values) over the defaults.
Prints per video and pooled mean / median position error, mean orientation error, share
> 2 m, the share of the mean from frames > 2 m off, and the ends ratio (first + last 10
frames' mean over the video's mean). With ``--out`` the per-frame errors, estimates and
the labels are written to ``DIR/VARIANT-verify|noverify.npz`` for analysis.

``--odometry NAME=odometry.KEY=VALUE`` (repeatable) runs every variant with each visual
odometry config (TOML values over configs/odometry.toml; ``NAME=`` alone: the defaults),
for the query and the calibration pairs alike; the rows are then named
``VARIANT@NAME``. E.g. ``--odometry dir= --odometry metric=odometry.metric_step=true``.

``--oracle M`` (a diagnosis, not a method: it reads the query's labels) adds the row
``oracleM``: the defaults on measurements whose frames with a candidate within M metres
of the label keep only the closest one (the others are left as they are), i.e. the
smoother with a perfect association wherever one of the top-K candidates is right.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.metrics import frame_errors
from carttrack.protocol import FoldLocalizer, lovo_folds, make_geometry, make_odometry, store_context
from carttrack.trackers import make_tracker

ENDS = 10


def variant_toml(spec: str, folder: Path) -> tuple[str, Path | None]:
    name, _, body = spec.partition("=")
    if not body.strip():
        return name, None
    sections: dict[str, list[str]] = {}
    for item in body.split(";"):
        key, _, value = item.partition("=")
        sec, _, k = key.strip().partition(".")
        sections.setdefault(sec, []).append(f"{k} = {value.strip()}")
    text = "\n".join(f"[{s}]\n" + "\n".join(v) for s, v in sections.items()) + "\n"
    tomllib.loads(text)
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{name}.toml"
    p.write_text(text)
    return name, p


def oracle_association(meas, video, within_m: float):
    """``meas`` with only the candidate closest to the label at rank 0 on every frame that has
    one within ``within_m`` (diagnosis: uses the query's labels)."""
    d = np.linalg.norm(meas.pos_m - video.pos_m[:, None, :], axis=2)
    d[~meas.valid] = np.inf
    best, keep = d.argmin(1), d.min(1) <= within_m
    ii = np.nonzero(keep)[0]
    pos, hd, valid = meas.pos_m.copy(), meas.heading_rad.copy(), meas.valid.copy()
    pos[ii, 0], hd[ii, 0] = meas.pos_m[ii, best[ii]], meas.heading_rad[ii, best[ii]]
    valid[ii] = False
    valid[ii, 0] = True
    return replace(meas, pos_m=pos, heading_rad=hd, valid=valid)


def standing_zero(od, steps, sigma_m: float):
    """``od`` (an Odometry) with its standing steps (``steps.reason == R_STATIC``) as a measured
    displacement (0, 0) of std ``sigma_m``."""
    from carttrack.geometry.odometry import R_STATIC
    st = steps.reason == R_STATIC
    dpos = od.dpos_m.copy()
    sig = od.sigma_xy_m.copy()
    dpos[st] = 0.0
    sig[st] = sigma_m
    return replace(od, dpos_m=dpos, sigma_xy_m=sig)


def summary(rows, label):
    pe = np.concatenate([r["pe"] for r in rows])
    oe = np.concatenate([r["oe"] for r in rows])
    ends = [np.r_[r["pe"][:ENDS], r["pe"][-ENDS:]].mean() / r["pe"].mean() for r in rows]
    big = pe > 2.0
    return (f"{label:>28} all: {pe.mean():.3f} m (median {np.median(pe):.3f}) {oe.mean():.2f} deg "
            f">2m {big.mean():.2%} (share of mean {pe[big].sum() / pe.sum():.1%}) ends max {max(ends):.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--videos", default="0,1,2,4,6")
    ap.add_argument("--verify", default="off,on")
    ap.add_argument("--tracker", default="smoother")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--oracle", type=float, default=None, metavar="M")
    ap.add_argument("--odometry", action="append", default=[], metavar="NAME=odometry.KEY=VALUE",
                    help="visual odometry config variants (each row runs with each; default: the defaults only)")
    ap.add_argument("--standing", type=float, action="append", default=[], metavar="M",
                    help="also run every variant with the visual odometry's standing steps as a measured zero "
                         "displacement of std M (query and calibration pairs)")
    a = ap.parse_args(argv)
    cache = default_cache_dir()
    tmp = Path(tempfile.mkdtemp())
    variants = [variant_toml(s, tmp) for s in (a.variant or ["base="])]
    ds = load_dataset(a.data)
    videos = [int(v) for v in a.videos.split(",")]
    modes = [m == "on" for m in a.verify.split(",")]
    geometry = make_geometry(cache, None, False, a.seed) if any(modes) else None
    odometries = [(name, make_odometry(cache, path, False, a.seed))
                  for name, path in (variant_toml(s, tmp / "odometry") for s in a.odometry)] if a.odometry \
        else [("", make_odometry(cache, None, False, a.seed))]
    folds = FoldLocalizer(cache, 10, a.seed)
    rows: dict[tuple[str, bool], list[dict]] = {}
    t_start = time.time()
    print(f"load {os.getloadavg()[0]:.1f}", flush=True)
    for video, refs in lovo_folds(ds, videos):
        base = folds.localize("cnn", video, refs).measurements
        for oname, vo in odometries:
            vq = vo.estimate(video, refs)
            tag = f"@{oname}" if a.odometry else ""
            for verified in modes:
                meas = geometry.verify(base, video, refs) if verified else base
                meas = replace(meas, odometry=vq)
                ctx = store_context("cnn", refs, cache, 10, a.seed, geometry=geometry if verified else None,
                                    odometry=vo)
                runs = [(name + tag, path, meas, ctx) for name, path in variants]
                for sm in a.standing:
                    cal = [(replace(m, odometry=standing_zero(m.odometry, vo.steps(v, [r for r in refs if r.video_id != v.video_id]), sm)), v)
                           for m, v in ctx.calibration]
                    sctx = replace(ctx, calibration=cal)
                    sq = replace(meas, odometry=standing_zero(vq, vo.steps(video, refs), sm))
                    runs += [(f"{name}+stand{sm:g}{tag}", path, sq, sctx) for name, path in variants]
                if a.oracle is not None:
                    runs.append((f"oracle{a.oracle:g}{tag}", None, oracle_association(meas, video, a.oracle), ctx))
                for name, path, meas_v, ctx_v in runs:
                    c = replace(ctx_v)
                    c.config_path = path
                    t0 = time.perf_counter()
                    try:
                        traj = make_tracker(a.tracker, c).track(meas_v)
                    except RuntimeError as e:  # a variant that fails (gtsam) is reported, the others go on
                        print(f"video {video.video_id} {name}: failed: {str(e).strip().splitlines()[0]}", flush=True)
                        continue
                    secs = time.perf_counter() - t0
                    pe, oe = frame_errors(traj, video)
                    r = dict(video=video.video_id, pe=pe, oe=oe, est_pos_m=traj.pos_m, est_heading_rad=traj.heading_rad,
                             gt_pos_m=video.pos_m, gt_heading_rad=video.heading_rad,
                             start=str((traj.extra or {}).get("start", "")))
                    rows.setdefault((name, verified), []).append(r)
                    big = pe > 2.0
                    e = np.r_[pe[:ENDS], pe[-ENDS:]].mean() / pe.mean()
                    print(f"video {video.video_id} {'verify' if verified else 'noverify'} {name:>20}: {pe.mean():.3f} m "
                          f"max {pe.max():.2f} {oe.mean():.2f} deg >2m {big.mean():.2%} (share {pe[big].sum() / pe.sum():.1%}) "
                          f"ends {e:.2f} start {r['start']} [{secs:.0f} s]", flush=True)
    print(f"wall {time.time() - t_start:.0f} s, load {os.getloadavg()[0]:.1f}")
    for (name, verified), rs in rows.items():
        print(summary(rs, f"{name} {'verify' if verified else 'noverify'}"))
        if a.out is not None:
            a.out.mkdir(parents=True, exist_ok=True)
            np.savez(a.out / f"{name}-{'verify' if verified else 'noverify'}.npz",
                     **{f"{k}_{r['video']}": v for r in rs for k, v in r.items() if k not in ("video", "start")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
