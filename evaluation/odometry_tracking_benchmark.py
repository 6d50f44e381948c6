#!/usr/bin/env python3
"""Odometry in the trackers on the real EgoCart data (leave-one-video-out).

For every fold (one labelled video held out, the others the reference set) the ``cnn``
localizer's top-K candidates are used as they are and geometrically verified, and every
tracker runs on both without and with visual odometry
(:class:`carttrack.geometry.odometry.VisualOdometry`, estimated for the query against
the fold's reference videos and for every calibration pair against the other reference
videos): one :func:`carttrack.protocol.evaluate_lovo` run with ``verify="both"`` and
``odometry="both"``, so every method sees the same frames. Reported per video and
pooled: mean / median position error, mean orientation error, share > 2 m, and the
mean error over the first and last 10 frames against the video's mean (the ends of a
smoothed track); the odometry's own error against the labelled heading change and its
time per frame.

usage: python evaluation/odometry_tracking_benchmark.py --data DIR [--out evaluation/results_odometry_tracking.md]
       [--videos 0,1,2,4,6] [--trackers pf,smoother,fixedlag,ukf] [--cache DIR]
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from carttrack.angles import wrap_rad
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import evaluate_lovo

VIDEOS = (0, 1, 2, 4, 6)
TRACKERS = ("pf", "smoother", "fixedlag", "ukf")
ENDS = 10  # frames at each end


class TimedOdometry:
    """A VisualOdometry that records, per call, the video, its frames and the seconds."""

    def __init__(self, vo):
        self.vo = vo
        self.calls = []
        self.results = {}

    def estimate(self, video, reference):
        t0 = time.perf_counter()
        od = self.vo.estimate(video, reference)
        self.calls.append((video.video_id, len(video.names), time.perf_counter() - t0))
        self.results[(video.video_id, tuple(r.video_id for r in reference))] = od
        return od


def ends_ratio(pe: np.ndarray) -> tuple[float, float]:
    e = np.r_[pe[:ENDS], pe[-ENDS:]]
    return float(e.mean()), float(e.mean() / pe.mean()) if pe.mean() > 0 else float("nan")


def method_table(ev, methods) -> str:
    head = ("| video | method | mean pos (m) | median pos (m) | mean ori (deg) | > 2 m | first+last 10 frames (m) | "
            "ends / video mean |")
    out = [head, "|---|---|---|---|---|---|---|---|"]
    for v in ev.videos + [None]:
        for m in methods:
            rs = [r for r in ev.results if r.method == m and (v is None or r.video == v)]
            pe, oe = np.concatenate([r.pe for r in rs]), np.concatenate([r.oe for r in rs])
            ends = [ends_ratio(r.pe) for r in rs]
            e_m = np.mean([e for e, _ in ends])
            ratio = (f"{ends[0][1]:.2f}" if v is not None else
                     f"max {max(q for _, q in ends):.2f} (mean {np.mean([q for _, q in ends]):.2f})")
            out.append(f"| {'all' if v is None else v} | {m} | {pe.mean():.3f} | {np.median(pe):.3f} | {oe.mean():.2f} | "
                       f"{(pe > 2.0).mean():.2%} | {e_m:.3f} | {ratio} |".replace("%", " %"))
    return "\n".join(out) + "\n"


def odometry_table(ds, timed: TimedOdometry, videos) -> str:
    out = ["| video | steps with rotation | rotation err mean / median / p95 (deg) | labelled change mean (deg) | "
           "steps with direction | direction err median (deg, moved >= 5 cm) | ms per frame (this run) |",
           "|---|---|---|---|---|---|---|"]
    for v in videos:
        video = ds.video(v)
        od = next(o for (q, refs), o in timed.results.items() if q == v and v not in refs and len(refs) == len(videos) - 1)
        h, p = video.heading_rad, video.pos_m
        true = np.r_[np.nan, wrap_rad(np.diff(h))]
        ok = od.has_rotation
        err = np.degrees(np.abs(wrap_rad(od.dtheta_rad[ok] - true[ok])))
        d = np.diff(p, axis=0)
        fwd = np.cos(h[:-1]) * d[:, 0] + np.sin(h[:-1]) * d[:, 1]
        lat = -np.sin(h[:-1]) * d[:, 0] + np.cos(h[:-1]) * d[:, 1]
        tdir = np.r_[np.nan, np.arctan2(lat, fwd)]
        moved = np.r_[False, np.hypot(fwd, lat) >= 0.05]
        okd = od.has_direction & moved
        derr = np.degrees(np.abs(wrap_rad(od.dir_rad[okd] - tdir[okd])))
        secs = [s for q, n, s in timed.calls if q == v]
        ms = 1e3 * secs[0] / len(video.names) if secs else float("nan")
        rot = (f"{err.mean():.2f} / {np.median(err):.2f} / {np.percentile(err, 95):.2f} | "
               f"{np.degrees(np.abs(true[ok])).mean():.2f}") if len(err) else "- | -"
        out.append(f"| {v} | {ok.mean():.1%} | {rot} | {od.has_direction.mean():.1%} | "
                   f"{f'{np.median(derr):.1f}' if len(derr) else '-'} | {ms:.1f} |".replace("%", " %"))
    return "\n".join(out) + "\n"


def targets(ev) -> str:
    def pooled(m):
        rs = [r for r in ev.results if r.method == m]
        return np.concatenate([r.pe for r in rs]).mean(), np.concatenate([r.oe for r in rs]).mean(), \
            max(ends_ratio(r.pe)[1] for r in rs)
    lines = []
    for m, pos_t, ori_t in (("cnn+odom+smoother", 0.36, 4.0), ("cnn+verify+odom+smoother", 0.30, 3.0)):
        if m not in ev.methods:
            continue
        pe, oe, q = pooled(m)
        lines.append(f"- {m}: mean position {pe:.3f} m (target <= {pos_t}: {'met' if pe <= pos_t else 'NOT met'}), "
                     f"mean orientation {oe:.2f} deg (target <= {ori_t}: {'met' if oe <= ori_t else 'NOT met'}), "
                     f"worst video's ends / mean {q:.2f} (target <= 1.5: {'met' if q <= 1.5 else 'NOT met'})")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ["CARTTRACK_DATA"]) if os.environ.get("CARTTRACK_DATA")
                    else None, required=not os.environ.get("CARTTRACK_DATA"))
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results_odometry_tracking.md")
    ap.add_argument("--videos", default=",".join(map(str, VIDEOS)))
    ap.add_argument("--trackers", default=",".join(TRACKERS))
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=None)
    args = ap.parse_args(argv)
    from carttrack.protocol import make_geometry, make_odometry
    cache = args.cache or default_cache_dir()
    ds = load_dataset(args.data)
    videos = [int(v) for v in args.videos.split(",")]
    trackers = [t for t in args.trackers.split(",") if t]
    start = datetime.datetime.now(datetime.timezone.utc)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    timed = TimedOdometry(make_odometry(cache, None, False, args.seed))
    ev = evaluate_lovo(ds, ("cnn",), ("none", *trackers), args.k, cache, args.seed, videos, verify="both",
                       odometry="both", visual_odometry=timed, geometry=make_geometry(cache, None, False, args.seed))
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    methods = ev.methods
    order = ["cnn", "cnn+verify"] + [f"{loc}{o}+{t}" for t in trackers for loc in ("cnn", "cnn+verify")
                                      for o in ("", "+odom")]
    methods = [m for m in order if m in methods] + [m for m in methods if m not in order]
    cmd = "python evaluation/odometry_tracking_benchmark.py " + " ".join(sys.argv[1:] if argv is None else argv)
    text = f"""# Odometry in the trackers: leave-one-video-out on EgoCart

- command: `{cmd}`
- data: {args.data} (test videos {','.join(map(str, videos))}; each against the other labelled ones of this list)
- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}
- date: {start.isoformat(timespec='seconds')}; wall time {wall:.0f} s; load average {load0[0]:.1f} at the start,
  {load1[0]:.1f} at the end (shared machine: timings are under load)
- localizer: `cnn` top-{args.k}, as is (`cnn`) and geometrically verified (`cnn+verify`); `+odom`: the trackers with
  visual odometry (query and calibration pairs); every method on the same frames
- ends: mean position error over the first and last {ENDS} frames of a video, and its ratio to the video's mean
  (pooled row: the worst video's ratio, and the mean ratio)

## Targets (pooled; issue 11)

{targets(ev)}
## Errors per video and pooled

{method_table(ev, methods)}
## The visual odometry against the labels (the query's, per fold)

{odometry_table(ds, timed, videos)}
Time per frame: the wall time of `VisualOdometry.estimate` on the query in this run (local features
cached by the verification; under the load above).
"""
    atomic_write_text(args.out, text)
    print(text)
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
