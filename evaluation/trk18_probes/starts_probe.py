# Probe of helper trk18 (2026-12-16), kept for the record of evaluation/results_tracker_speed.md.
"""The smoother's two starts on every fold of the real leave-one-video-out benchmark
(cnn, odometry on as by default; verification off, or on with ``--verify``): for each
start its objective after the selection rounds (``smoother.sequence_select_rounds``),
its objective after all rounds, and the mean position / orientation error of its final
trajectory; which start the default picks, and whether that is the more accurate one.

Each start is run to the end with the smoother's own ``smooth`` (the same calls as
``SmootherTracker.track`` makes for the chosen one; the chosen start's final trajectory is
checked to equal the tracker's output bit for bit).

usage: python evaluation/trk18_probes/starts_probe.py DATA [--verify] [--no-odometry] [--synthetic]
       [--videos 0,1,...]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from carttrack.angles import wrap_rad
from carttrack.cache import default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import evaluate_lovo
from carttrack.trackers.factor_graph import velocities_of
from carttrack.trackers.smoother import SmootherTracker

RECORDS: dict = {}
_track = SmootherTracker.track


def _both_starts(self, measurements):
    traj = _track(self, measurements)
    sc = self.cfg.smoother
    terms = self.model.prepare(measurements)
    starts, _ = self.start(measurements, terms)
    fac = self.factors(measurements, terms)
    fac.speeds_from(starts["pf"])
    out = {}
    for name, init in starts.items():
        # the objective after each selection round (each a call of its own from the start, as
        # track's first call would stop there)
        per_round = [self.smooth(measurements, terms, init, k, fac).objective
                     for k in range(1, sc.sequence_select_rounds)]
        r = self.smooth(measurements, terms, init, sc.sequence_select_rounds if len(starts) > 1 else sc.iterations, fac)
        sel = per_round + [r.objective]
        if not r.converged and r.rounds < sc.iterations:
            r = self.smooth(measurements, terms, r.est, sc.iterations - r.rounds, fac,
                            velocities_of(r.values, len(measurements)) if fac.wnoa else None)
        out[name] = (sel, r.objective, r.est)
    RECORDS[measurements.names[0], len(measurements)] = (traj, out)
    return traj


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("data", type=Path)
    ap.add_argument("--verify", action="store_true")
    ap.add_argument("--videos", default="")
    ap.add_argument("--no-odometry", action="store_true")
    ap.add_argument("--synthetic", action="store_true", help="the synthetic store (DATA ignored)")
    a = ap.parse_args()
    SmootherTracker.track = _both_starts
    if a.synthetic:
        from carttrack.synthetic import SyntheticConfig, ensure_synthetic_store
        ds = load_dataset(ensure_synthetic_store(default_cache_dir(), SyntheticConfig(seed=0), progress=False))
    else:
        ds = load_dataset(a.data)
    vids = [int(v) for v in a.videos.split(",") if v] or None
    t0, l0 = time.time(), os.getloadavg()[0]
    evaluate_lovo(ds, ["cnn"], ["smoother"], 10, default_cache_dir(), 0, videos=vids, progress=False,
                  odometry=not a.no_odometry, **({} if a.synthetic else {"verify": bool(a.verify)}))
    print(f"{'synthetic store' if a.synthetic else 'real data'}, verify {'on' if a.verify else 'off'}, "
          f"odometry {'off' if a.no_odometry else 'on'}; {time.time() - t0:.0f} s, load {l0:.1f} -> "
          f"{os.getloadavg()[0]:.1f}")
    print("| video | frames | start | objective after rounds 1, 2, ... of the selection | final objective | mean pos (m) "
          "| mean ori (deg) | chosen | more accurate |")
    print("|---|---|---|---|---|---|---|---|---|")
    for v in vids or ds.labelled_ids:
        video = ds.video(v)
        key = (video.names[0], len(video))
        if key not in RECORDS:
            continue
        traj, out = RECORDS[key]
        chosen = traj.extra["start"]
        assert np.array_equal(out[chosen][2][:, :2], traj.pos_m), "the chosen start's rerun differs"
        err = {n: (float(np.hypot(*(e[:, :2] - video.pos_m).T).mean()),
                   float(np.degrees(np.abs(wrap_rad(e[:, 2] - video.heading_rad))).mean())) for n, (_, _, e) in out.items()}
        best = min(err, key=lambda n: err[n][0])
        for n, (sel, fin, _) in out.items():
            print(f"| {v} | {len(video)} | {n} | {', '.join(f'{x:.1f}' for x in sel)} | {fin:.1f} | {err[n][0]:.4f} | {err[n][1]:.2f} | "
                  f"{'yes' if n == chosen else ''} | {'yes' if n == best else ''} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
