#!/usr/bin/env python3
"""Can the trackers' per-frame uncertainty be trusted? Leave-one-video-out on EgoCart.

For every tracker (default: the smoother, with verification and visual odometry on, the
defaults of ``run``): the coverage of the 68 % / 95 % position ellipses and heading
intervals and the mean NEES, per video and pooled, before and after the covariance
calibration (:mod:`carttrack.uncertainty`, fitted per fold on the reference videos
only), the fitted factors of every fold, and the diagnostics of the causes: the
correlation time of the position errors (against the fixed ``likelihood_power``), the
high-frequency jitter of the labels (label noise), and the share of frames with a gross
error (data association). With ``--likelihood-powers`` the smoother's raw coverage is
also measured with other ``measurement.likelihood_power`` values (config override).

usage: python evaluation/uncertainty_benchmark.py --data DIR [--trackers smoother,pf,fixedlag,ukf]
       [--videos 0,1] [--likelihood-powers 0.3] [--out evaluation/results_uncertainty.md]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from carttrack.benchmarking import add_common_options, command, data_path, load, machine, now
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import evaluate_lovo
from carttrack.reports import coverage_markdown, write_reports
from carttrack.uncertainty import CoverageStats, FrameNEES

HERE = Path(__file__).resolve().parent


def correlation_time_frames(x: np.ndarray, max_lag: int = 600) -> int:
    """First lag at which the autocorrelation of ``x`` (mean removed) drops below 1/e."""
    x = np.asarray(x, float) - np.mean(x)
    v = float(np.dot(x, x))
    if v <= 0:
        return 0
    for lag in range(1, min(max_lag, len(x) - 1)):
        if np.dot(x[:-lag], x[lag:]) / v < np.exp(-1):
            return lag
    return max_lag


def label_jitter_m(video, half: int = 5) -> float:
    """RMS of the labels about their own centred moving average (+-``half`` frames): a
    lower bound on the labels' high-frequency noise (a cart does not jitter at 60 Hz)."""
    p = np.asarray(video.pos_m, float)
    k = np.ones(2 * half + 1) / (2 * half + 1)
    sm = np.stack([np.convolve(p[:, j], k, mode="same") for j in range(2)], 1)
    r = (p - sm)[half:-half]
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


def diagnostics(ev, ds, method: str) -> str:
    rows = ["| video | frames | frame step (s) | error corr. time x (frames) | y (frames) | heading (frames) | "
            "label jitter (m) | > 1 m (%) | raw pos 95 % on frames <= 1 m | raw pos 95 % on frames > 1 m |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for v in ev.videos:
        r = ev.get(method, v)
        traj = r.raw_trajectory or r.trajectory
        video = ds.video(v)
        e = traj.pos_m - video.pos_m
        from carttrack.angles import angle_diff_rad
        eh = angle_diff_rad(traj.heading_rad, video.heading_rad)
        n = FrameNEES.of(traj, video.pos_m, video.heading_rad)
        far = r.pe > 1.0
        thr = 5.991
        near_cov = np.mean(n.position[~far] <= thr) if (~far).any() else float("nan")
        far_cov = np.mean(n.position[far] <= thr) if far.any() else float("nan")
        step = float(np.median(np.diff(video.t_s))) if len(video) > 1 else float("nan")
        rows.append(f"| {v} | {len(video)} | {step:.3f} | {correlation_time_frames(e[:, 0])} | "
                    f"{correlation_time_frames(e[:, 1])} | {correlation_time_frames(eh)} | {label_jitter_m(video):.3f} | "
                    f"{100 * far.mean():.1f} | {100 * near_cov:.1f} % | "
                    f"{'-' if not far.any() else f'{100 * far_cov:.1f} %'} |")
    return "\n".join(rows) + "\n"


def fitted(ev, method: str) -> str:
    rows = ["| test video | reference videos | pos scale | pos floor (m) | heading scale | heading floor (deg) | "
            "ref. frames | ref. runs: raw pos 95 % / 68 % | after | raw heading 95 % / 68 % | after |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for v in ev.videos:
        r = ev.get(method, v)
        c = r.cov_calibration
        if c is None or c.info.get("reason"):
            rows.append(f"| {v} | - | not calibrated: {c.info.get('reason') if c else 'off'} |||||||||")
            continue
        f = c.info["fit_coverage"]
        refs = ",".join(str(x) for x in ev.videos if x != v)
        rows.append(f"| {v} | {refs} | {c.pos_scale_text()} | {c.pos_floor_m:.3f} | {c.heading_scale:.2f} | "
                    f"{np.degrees(c.heading_floor_rad):.2f} | {c.info['frames']} | "
                    f"{100 * f['raw_pos_cover_95']:.1f} / {100 * f['raw_pos_cover_68']:.1f} % | "
                    f"{100 * f['pos_cover_95']:.1f} / {100 * f['pos_cover_68']:.1f} % | "
                    f"{100 * f['raw_heading_cover_95']:.1f} / {100 * f['raw_heading_cover_68']:.1f} % | "
                    f"{100 * f['heading_cover_95']:.1f} / {100 * f['heading_cover_68']:.1f} % |")
    return "\n".join(rows) + "\n"


def targets(ev, method: str) -> str:
    rows = ["| video | pos 95 % in [90, 98] | pos 68 % in [60, 76] | heading 95 % in [90, 98] | "
            "heading 68 % in [60, 76] |", "|---|---|---|---|---|"]
    for v in ev.videos + [None]:
        c = ev.coverage(method, v)

        def ok(x, lo, hi):
            return f"{100 * x:.1f} % {'ok' if lo <= 100 * x <= hi else 'MISSED'}"
        rows.append(f"| {'all' if v is None else v} | {ok(c.pos_cover_95, 90, 98)} | {ok(c.pos_cover_68, 60, 76)} | "
                    f"{ok(c.heading_cover_95, 90, 98)} | {ok(c.heading_cover_68, 60, 76)} |")
    return "\n".join(rows) + "\n"


def power_runs(ds, args, cache, videos, powers) -> str:
    rows = ["| likelihood_power | video | raw pos 95 % | raw pos 68 % | raw pos NEES median | raw heading 95 % | "
            "mean pos err (m) |", "|---|---|---|---|---|---|---|"]
    for p in powers:
        with tempfile.TemporaryDirectory() as d:
            (Path(d) / "smoother.toml").write_text(f"[measurement]\nlikelihood_power = {p}\n")
            ev = evaluate_lovo(ds, ["cnn"], ["smoother"], args.k, cache, args.seed, videos, config_dir=Path(d),
                               calibrate_covariance=False)
        for v in ev.videos + [None]:
            c = ev.coverage("cnn+smoother", v)
            s = ev.stats("cnn+smoother", v)
            rows.append(f"| {p} | {'all' if v is None else v} | {100 * c.pos_cover_95:.1f} % | "
                        f"{100 * c.pos_cover_68:.1f} % | {c.pos_nees_median:.2f} | {100 * c.heading_cover_95:.1f} % | "
                        f"{s.pos_mean_m:.3f} |")
    return "\n".join(rows) + "\n"


def dump(ev, ds, path: Path) -> None:
    from carttrack.angles import angle_diff_rad
    from carttrack.cache import atomic_save_npz
    arrays = {}
    for r in ev.results:
        t = r.raw_trajectory or r.trajectory
        if t.cov is None:
            continue
        v = ds.video(r.video)
        tag = f"{r.method}|{r.video}"
        arrays[f"q_err|{tag}"] = t.pos_m - v.pos_m
        arrays[f"q_cov|{tag}"] = t.cov
        arrays[f"q_herr|{tag}"] = angle_diff_rad(t.heading_rad, v.heading_rad)
        s = getattr(r.cov_calibration, "sample", None)
        if s is not None:
            arrays[f"r_err|{tag}"], arrays[f"r_cov|{tag}"] = s.pos_err_m, s.cov_pos
            arrays[f"r_herr|{tag}"], arrays[f"r_var|{tag}"] = s.heading_err_rad, s.var_heading
    atomic_save_npz(path, **arrays)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_options(ap, HERE / "results_uncertainty.md", default_trackers="smoother")
    ap.add_argument("--videos", default=None, help="comma-separated test videos (default: every labelled video)")
    ap.add_argument("--likelihood-powers", default="", help="also measure the smoother's raw coverage with these "
                    "measurement.likelihood_power values (comma-separated; default: none)")
    ap.add_argument("--no-verify", action="store_true", help="no geometric verification (on by default)")
    ap.add_argument("--no-odometry", action="store_true", help="no visual odometry (on by default)")
    ap.add_argument("--dump", type=Path, default=None, help="also write the per-frame errors and covariances "
                    "(reference runs of every fit, raw query runs) to this .npz")
    ap.add_argument("--artifacts", type=Path, default=HERE / "uncertainty_artifacts",
                    help="folder of the evaluate reports and plots (reliability.png)")
    args = ap.parse_args(argv)
    cache = args.cache or default_cache_dir()
    ds = load_dataset(data_path(ap, args))
    videos = [int(v) for v in args.videos.split(",")] if args.videos else None
    trackers = [t for t in args.trackers.split(",") if t]
    started, load0 = now(), load()
    t0 = time.perf_counter()
    ev = evaluate_lovo(ds, ["cnn"], trackers, args.k, cache, args.seed, videos, calibrate_covariance=True,
                       verify=False if args.no_verify else None, odometry=not args.no_odometry)
    wall = time.perf_counter() - t0
    header = (f"# Uncertainty: coverage of the trackers' covariance, leave-one-video-out\n\n"
              f"- command: `{command('uncertainty_benchmark.py', argv)}`\n- data: {args.data}\n"
              f"- machine: {machine()}\n- date: {started}\n- load at the start: {load0}; at the end: {load()}\n"
              f"- localizer: cnn (1-NN retrieval, top-{args.k}), geometric verification "
              f"{'off' if args.no_verify else 'on'}, visual odometry {'off' if args.no_odometry else 'on'} "
              "(both on: the defaults of `run` and `evaluate`)\n"
              f"- wall time of the evaluation (tracking, covariance calibration fits included): {wall:.0f} s\n\n")
    write_reports(ev, args.artifacts, None, header)
    if args.dump is not None:
        dump(ev, ds, args.dump)
    md = header
    md += ("## After the covariance calibration (fitted per fold on the reference videos only)\n\n"
           + coverage_markdown(ev))
    md += "\n## Before: the trackers' own covariance\n\n" + coverage_markdown(ev, raw=True)
    for t in trackers:
        m = f"cnn+{t}"
        if m not in ev.methods or ev.coverage(m) is None:
            continue
        md += f"\n## {m}: targets, after calibration\n\n" + targets(ev, m)
        md += f"\n## {m}: what was fitted on what\n\n" + fitted(ev, m)
        md += f"\n## {m}: diagnostics of the raw covariance\n\n" + diagnostics(ev, ds, m)
    powers = [float(x) for x in args.likelihood_powers.split(",") if x.strip()]
    if powers:
        md += ("\n## Smoother, raw coverage with other likelihood_power values (config override, no covariance "
               "calibration)\n\n" + power_runs(ds, args, cache, videos, powers))
    md += f"\n## Plots\n\n- `{args.artifacts.name}/reliability.png`: expected against observed coverage (pooled)\n"
    md += f"- `{args.artifacts.name}/trajectories_videoN.png`: the 95 % ellipses of every 30th frame\n"
    notes = HERE / "uncertainty_analysis.md"
    if notes.is_file():
        md += "\n" + notes.read_text()
    atomic_write_text(args.out, md)
    print(md)
    pooled = {m: ev.coverage(m) for m in ev.methods}
    for m, c in pooled.items():
        if isinstance(c, CoverageStats):
            print(f"{m}: {c.summary()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
