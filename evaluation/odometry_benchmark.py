"""Visual odometry against the labels, leave-one-video-out (issue 11, item 6: the odometry's own error and speed).

For every labelled video q, the camera (carttrack.geometry.calibrate) and the odometry's
sigmas are calibrated on the other labelled videos only; then every consecutive step of q
is estimated and compared with q's labels:

* heading change error |dtheta - labelled change| (degrees) on the steps with a rotation;
* direction error |dir - labelled direction of the displacement| on the full steps moving
  at least 0.1 m (labelled);
* share of steps full / rotation-only / empty (and why);
* coverage of the 68 % and 95 % intervals (|err| <= sigma, <= 1.96 sigma);
* time per frame pair with the local features already in memory, and SIFT extraction time
  per image measured separately (on a sample of images, not cached);
* with ``metric_step = true`` in the config: the metric step (floor plane) against the
  labelled displacement: share of steps with one (floor / standing), the length and
  per-axis errors (m), the coverage of its sigma, against the error of a constant step
  (the reference videos' median labelled step) and of the previous labelled step (an
  oracle of the local speed).

    python evaluation/odometry_benchmark.py --data /work/shared/egocart
"""
from __future__ import annotations

import argparse
import datetime as dt
import logging
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from carttrack.angles import wrap_rad
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.geometry.local_features import SiftExtractor
from carttrack.geometry.odometry import EMPTY, FULL, REASONS, ROTATION, S_FLOOR, S_STANDING, SCALE_REASONS, VisualOdometry

MIN_STEP_M = 0.1


def labelled_steps(v):
    """Per step i (from i - 1): labelled heading change, displacement length and direction
    in the earlier body frame (NaN at step 0)."""
    dth = np.r_[np.nan, wrap_rad(np.diff(v.heading_rad))]
    dp = np.diff(v.pos_m, axis=0)
    h0 = v.heading_rad[:-1]
    fwd = np.cos(h0) * dp[:, 0] + np.sin(h0) * dp[:, 1]
    left = -np.sin(h0) * dp[:, 0] + np.cos(h0) * dp[:, 1]
    return dth, np.r_[np.nan, np.hypot(fwd, left)], np.r_[np.nan, np.arctan2(left, fwd)]


def stats_deg(err_rad):
    e = np.degrees(np.abs(np.asarray(err_rad, float)))
    if not len(e):
        return dict(n=0, mean=np.nan, median=np.nan, p95=np.nan, max=np.nan)
    return dict(n=len(e), mean=e.mean(), median=np.median(e), p95=np.percentile(e, 95), max=e.max())


def fold_metrics(st, v, max_dt_s, max_rate_deg_per_s):
    dth_lab, step_m, dir_lab = labelled_steps(v)
    n = len(v)
    idx = np.arange(1, n)
    rot = st.kind[idx] != EMPTY
    th_err = wrap_rad(st.dtheta_rad[idx] - dth_lab[idx])
    full_mv = (st.kind[idx] == FULL) & (step_m[idx] >= MIN_STEP_M)
    dir_err = wrap_rad(st.dir_rad[idx] - dir_lab[idx])
    z_th = np.abs(th_err[rot]) / st.sigma_theta_rad[idx][rot]
    z_dir = np.abs(dir_err[full_mv]) / st.sigma_dir_rad[idx][full_mv]
    within = st.dt_s[idx] <= max_dt_s
    return dict(
        steps=n - 1, within_gap=int(within.sum()),
        full=float(np.mean(st.kind[idx] == FULL)), rot=float(np.mean(st.kind[idx] == ROTATION)),
        empty=float(np.mean(st.kind[idx] == EMPTY)),
        reasons={REASONS[r]: int(np.sum(st.reason[idx] == r)) for r in np.unique(st.reason[idx])},
        th=stats_deg(th_err[rot]), th_full=stats_deg(th_err[rot & (st.kind[idx] == FULL)]),
        th_rot=stats_deg(th_err[st.kind[idx] == ROTATION]),
        lab_change_deg=float(np.degrees(np.mean(np.abs(dth_lab[idx][rot])))) if rot.any() else np.nan,
        th_over5=int(np.sum(np.degrees(np.abs(th_err[rot])) > 5.0)),
        dir=stats_deg(dir_err[full_mv]), moving_full=int(full_mv.sum()),
        moving=int(np.sum(step_m[idx] >= MIN_STEP_M)),
        lab_dir_deg=float(np.degrees(np.median(np.abs(dir_lab[idx][full_mv])))) if full_mv.any() else np.nan,
        cov_th=(float(np.mean(z_th <= 1)), float(np.mean(z_th <= 1.96))) if len(z_th) else (np.nan, np.nan),
        cov_dir=(float(np.mean(z_dir <= 1)), float(np.mean(z_dir <= 1.96))) if len(z_dir) else (np.nan, np.nan),
        raw=dict(th=th_err[rot], z_th=z_th, dir=dir_err[full_mv], z_dir=z_dir, kind=st.kind[idx],
                 lab=dth_lab[idx][rot], th_full=th_err[rot & (st.kind[idx] == FULL)],
                 th_rot=th_err[st.kind[idx] == ROTATION]),
        lab_rate_over=float(np.mean(np.abs(dth_lab[idx][within]) > np.radians(max_rate_deg_per_s) * st.dt_s[idx][within]))
        if within.any() else np.nan,
    )


def metric_metrics(st, v, ref):
    """The metric step against the labels (steps 1..N-1 within the time-gap limit)."""
    dp = np.diff(v.pos_m, axis=0)
    h0 = v.heading_rad[:-1]
    lab = np.column_stack([np.cos(h0) * dp[:, 0] + np.sin(h0) * dp[:, 1], -np.sin(h0) * dp[:, 0] + np.cos(h0) * dp[:, 1]])
    lab_len = np.hypot(lab[:, 0], lab[:, 1])
    idx = np.arange(1, len(v))
    sr = st.scale_reason[idx]
    has = np.isfinite(st.dpos_m[idx, 0])
    floor, standing = sr == S_FLOOR, sr == S_STANDING
    est = st.dpos_m[idx]
    err_len = np.abs(np.hypot(est[:, 0], est[:, 1]) - lab_len)
    err_ax = np.abs(est - lab)
    z = err_ax / st.sigma_xy_m[idx][:, None]
    ref_steps = np.concatenate([np.linalg.norm(np.diff(r.pos_m, axis=0), axis=1) for r in ref])
    const = float(np.median(ref_steps))
    within = st.dt_s[idx] <= 1.5
    prev = np.abs(lab_len[1:] - lab_len[:-1])
    return dict(steps=len(idx), floor=float(floor.mean()), standing=float(standing.mean()), has=float(has.mean()),
                reasons={SCALE_REASONS[r]: int(np.sum(sr == r)) for r in np.unique(sr)},
                raw=dict(len_floor=err_len[floor], len_stand=err_len[standing], fwd=err_ax[floor, 0],
                         lat=err_ax[floor, 1], z=z[has].reshape(-1),
                         const_all=np.abs(lab_len[within] - const), const_floor=np.abs(lab_len[floor] - const),
                         prev=prev[within[1:]], lab_floor=lab_len[floor]))


def mstats(e):
    e = np.asarray(e, float)
    if not len(e):
        return "—"
    return f"{np.median(e):.3f} / {np.percentile(e, 95):.3f} / {e.mean():.3f}"


def pooled(folds):
    cat = lambda k: np.concatenate([f["raw"][k] for f in folds])  # noqa: E731
    kind = cat("kind")
    z_th, z_dir = cat("z_th"), cat("z_dir")
    return dict(
        steps=sum(f["steps"] for f in folds), within_gap=sum(f["within_gap"] for f in folds),
        full=float(np.mean(kind == FULL)), rot=float(np.mean(kind == ROTATION)), empty=float(np.mean(kind == EMPTY)),
        th=stats_deg(cat("th")), th_full=stats_deg(cat("th_full")), th_rot=stats_deg(cat("th_rot")),
        lab_change_deg=float(np.degrees(np.mean(np.abs(cat("lab"))))),
        th_over5=sum(f["th_over5"] for f in folds), dir=stats_deg(cat("dir")),
        moving_full=sum(f["moving_full"] for f in folds), moving=sum(f["moving"] for f in folds),
        cov_th=(float(np.mean(z_th <= 1)), float(np.mean(z_th <= 1.96))),
        cov_dir=(float(np.mean(z_dir <= 1)), float(np.mean(z_dir <= 1.96))),
        reasons={k: sum(f["reasons"].get(k, 0) for f in folds) for k in sorted({k for f in folds for k in f["reasons"]})},
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="EgoCart root (training_list.csv, images/)")
    ap.add_argument("--videos", type=int, nargs="+", default=[0, 1, 2, 4, 6], help="labelled videos (LOVO)")
    ap.add_argument("--config", type=Path, default=None, help="odometry config TOML (default: the defaults)")
    ap.add_argument("--cache-dir", type=Path, default=None, help="feature cache (default: ~/.cache/carttrack)")
    ap.add_argument("--extract-sample", type=int, default=200, help="images timed for the SIFT extraction")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results_odometry.md")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    load0 = os.getloadavg()
    started = dt.datetime.now(dt.timezone.utc)
    cache = args.cache_dir or default_cache_dir()
    ds = load_dataset(args.data)
    videos = [ds.video(i) for i in args.videos]
    vo = VisualOdometry.from_file(args.config, cache, progress=False)
    t0 = time.perf_counter()
    for v in videos:  # the local features, once (read from the shared cache, or extracted and cached)
        vo.store.video_features(v)
    feat_load_s = time.perf_counter() - t0
    # SIFT extraction time, separately, on a sample of images (computed, not read from the cache)
    ex = SiftExtractor(vo.cfg.local_features)
    sample = [p for v in videos for p in v.image_paths[::max(1, len(v) // max(1, args.extract_sample // len(videos)))]]
    sample = sample[:args.extract_sample]
    t0 = time.perf_counter()
    for p in sample:
        ex.detect(ex.read_grey(p))
    extract_ms = 1000 * (time.perf_counter() - t0) / max(1, len(sample))

    folds = []
    for q in videos:
        ref = [v for v in videos if v.video_id != q.video_id]
        t0 = time.perf_counter()
        cam = vo.camera(ref)
        cam_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        cal = vo.calibration(ref, cam)
        cal_s = time.perf_counter() - t0
        before = dict(vo.timing)
        t0, c0 = time.perf_counter(), time.process_time()
        st = vo.steps(q, ref)
        el, cpu = time.perf_counter() - t0, time.process_time() - c0
        pairs = vo.timing["pairs"] - before.get("pairs", 0)
        m = fold_metrics(st, q, vo.cfg.odometry.max_dt_s, vo.cfg.odometry.max_turn_rate_deg_per_s)
        m.update(video=q.video_id, ms_per_step=1000 * el / max(1, len(q) - 1),
                 cpu_ms_per_step=1000 * cpu / max(1, len(q) - 1),
                 match_ms=1000 * (vo.timing["match_s"] - before.get("match_s", 0)) / max(1, pairs),
                 geom_ms=1000 * (vo.timing["geometry_s"] - before.get("geometry_s", 0)) / max(1, pairs),
                 cam_s=cam_s, cal_s=cal_s, focal=cam.focal_px, signs=(cam.yaw_sign, cam.lateral_sign),
                 sig=(np.degrees(cal.theta.sigma[0]), np.degrees(cal.theta.sigma[-1]),
                      np.degrees(cal.theta_rotation.sigma[0]), np.degrees(cal.dir.sigma[0]),
                      np.degrees(cal.dir.sigma[-1])))
        if vo.cfg.odometry.metric_step:
            m["metric"] = metric_metrics(st, q, ref)
            m["floor_ms"] = 1000 * (vo.timing["floor_s"] - before.get("floor_s", 0)) / max(1, pairs)
            sc = cal.scale
            m["scale"] = (sc.height_m, np.degrees(sc.pitch_rad), sc.xy.sigma[0], sc.xy.sigma[-1], sc.standing.sigma[0]) \
                if sc is not None else None
        folds.append(m)
        print(f"video {q.video_id}: dtheta mean {m['th']['mean']:.3f} median {m['th']['median']:.3f} "
              f"p95 {m['th']['p95']:.3f} deg; dir median {m['dir']['median']:.2f} deg; "
              f"{m['ms_per_step']:.1f} ms/step", flush=True)
    load1 = os.getloadavg()
    P = pooled(folds)
    f2 = lambda x: "—" if x is None or not np.isfinite(x) else f"{x:.2f}"  # noqa: E731
    f3 = lambda x: "—" if x is None or not np.isfinite(x) else f"{x:.3f}"  # noqa: E731
    pct = lambda x: "—" if not np.isfinite(x) else f"{100 * x:.1f}"  # noqa: E731
    out = []
    out.append("# Visual odometry between consecutive frames: error against the labels and speed (LOVO)\n")
    out.append(f"- command: `{' '.join(shlex.quote(a) for a in [sys.executable.split('/')[-1], *sys.argv])}`")
    out.append(f"- machine: {platform.node()}, {platform.platform()}, {os.cpu_count()} cores "
               f"(shared with other jobs), Python {platform.python_version()}")
    out.append(f"- date: {started.strftime('%Y-%m-%d %H:%M UTC')}; load average (1/5/15 min) at start "
               f"{load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f}, at end {load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f} "
               f"(all timings below are under this load)")
    out.append(f"- data: {args.data}, labelled videos {args.videos}; per fold the camera "
               f"(focal, yaw and lateral signs) and the sigmas are calibrated on the other {len(videos) - 1} videos")
    out.append(f"- config: {args.config or 'defaults (configs/odometry.toml)'}; "
               f"SIFT {vo.cfg.local_features.max_keypoints} keypoints, ratio {vo.cfg.odometry.ratio}, "
               f"{vo.cfg.odometry.ransac}, threshold {vo.cfg.odometry.ransac_threshold_px} px, "
               f"max dt {vo.cfg.odometry.max_dt_s} s, max turn rate {vo.cfg.odometry.max_turn_rate_deg_per_s} deg/s")
    out.append("")
    out.append("## Heading change (dtheta) vs the labelled change, on the steps with a rotation (full + rotation-only)\n")
    out.append("| video | steps | full % | rotation-only % | empty % | dtheta mean ° | median ° | p95 ° | max ° | "
               "\\|err\\| > 5° | labelled \\|change\\| per step ° | cov 68 % | cov 95 % |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m in folds + [dict(P, video="pooled")]:
        out.append(f"| {m['video']} | {m['steps']} | {pct(m['full'])} | {pct(m['rot'])} | {pct(m['empty'])} | "
                   f"{f3(m['th']['mean'])} | {f3(m['th']['median'])} | {f3(m['th']['p95'])} | {f2(m['th']['max'])} | "
                   f"{m['th_over5']} | {f2(m['lab_change_deg'])} | {pct(m['cov_th'][0])} | {pct(m['cov_th'][1])} |")
    out.append("\nBy kind (pooled): full steps dtheta mean/median/p95 "
               f"{f3(P['th_full']['mean'])}/{f3(P['th_full']['median'])}/{f3(P['th_full']['p95'])}° "
               f"(n = {P['th_full']['n']}); rotation-only steps {f3(P['th_rot']['mean'])}/"
               f"{f3(P['th_rot']['median'])}/{f3(P['th_rot']['p95'])}° (n = {P['th_rot']['n']}).")
    out.append("\nWhy steps are empty or rotation-only (pooled counts): "
               + ", ".join(f"{k} {v}" for k, v in P["reasons"].items()) + ".")
    out.append("\n## Direction of the displacement (dir) vs the labelled direction, full steps moving >= 0.1 m\n")
    out.append("| video | labelled steps >= 0.1 m | of them full | dir mean ° | median ° | p95 ° | "
               "labelled \\|dir\\| median ° | cov 68 % | cov 95 % |")
    out.append("|---|---|---|---|---|---|---|---|---|")
    for m in folds + [dict(P, video="pooled", lab_dir_deg=np.nan)]:
        out.append(f"| {m['video']} | {m['moving']} | {m['moving_full']} | {f2(m['dir']['mean'])} | "
                   f"{f2(m['dir']['median'])} | {f2(m['dir']['p95'])} | {f2(m['lab_dir_deg'])} | "
                   f"{pct(m['cov_dir'][0])} | {pct(m['cov_dir'][1])} |")
    out.append("\n## Calibration per fold and time\n")
    out.append("| held-out video | focal px | yaw / lateral sign | sigma_theta full, ahead → sideways ° | "
               "sigma_theta rotation-only ° | sigma_dir ahead → sideways ° | "
               "camera calib s | sigma calib s | ms per step (wall) | CPU ms per step | of it match ms | geometry ms | "
               "labelled steps beyond the turn gate % |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m in folds:
        s = m["sig"]
        out.append(f"| {m['video']} | {m['focal']:.1f} | {m['signs'][0]:+d} / {m['signs'][1]:+d} | "
                   f"{s[0]:.3g} → {s[1]:.3g} | {s[2]:.3g} | {s[3]:.3g} → {s[4]:.3g} | {m['cam_s']:.1f} | {m['cal_s']:.1f} | "
                   f"{m['ms_per_step']:.2f} | {m['cpu_ms_per_step']:.2f} | {m['match_ms']:.2f} | {m['geom_ms']:.2f} | {pct(m['lab_rate_over'])} |")
    if vo.cfg.odometry.metric_step:
        out.append("\n## Metric step (floor plane) vs the labelled displacement\n")
        out.append("Errors in m as median / p95 / mean. *floor*: steps with a floor-plane fit; *standing*: "
                   "static-flow steps (zero displacement). Baselines on the same video: a constant step (the "
                   "reference videos' median labelled step) on all steps within the gap limit and on the floor "
                   "steps, and the previous labelled step (an oracle of the local speed).\n")
        out.append("| video | floor % | standing % | none % | length err, floor | forward err | lateral err | "
                   "length err, standing | cov 68 / 95 % (per axis) | const step, all | const step, floor steps | "
                   "previous labelled step | height m / pitch ° | sigma m (many → few inliers) / standing | floor ms |")
        out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        cat = lambda k: np.concatenate([f["metric"]["raw"][k] for f in folds])  # noqa: E731
        for m in folds + [None]:
            if m is None:
                mm = dict(floor=np.mean(np.concatenate([np.full(f["metric"]["steps"], f["metric"]["floor"]) for f in folds])),
                          standing=np.mean(np.concatenate([np.full(f["metric"]["steps"], f["metric"]["standing"]) for f in folds])),
                          has=np.mean(np.concatenate([np.full(f["metric"]["steps"], f["metric"]["has"]) for f in folds])),
                          raw={k: cat(k) for k in folds[0]["metric"]["raw"]})
                name, scale, fms = "pooled", "", np.mean([f["floor_ms"] for f in folds])
            else:
                mm, name, fms = m["metric"], m["video"], m["floor_ms"]
                sc = m["scale"]
                scale = f"{sc[0]:.3f} / {sc[1]:+.1f}" if sc else "—"
            r = mm["raw"]
            z = r["z"]
            sig = "" if m is None or not m["scale"] else f"{m['scale'][2]:.3f} → {m['scale'][3]:.3f} / {m['scale'][4]:.3f}"
            out.append(f"| {name} | {pct(mm['floor'])} | {pct(mm['standing'])} | {pct(1 - mm['has'])} | "
                       f"{mstats(r['len_floor'])} | {mstats(r['fwd'])} | {mstats(r['lat'])} | {mstats(r['len_stand'])} | "
                       f"{pct(np.mean(z <= 1)) if len(z) else '—'} / {pct(np.mean(z <= 1.96)) if len(z) else '—'} | "
                       f"{mstats(r['const_all'])} | {mstats(r['const_floor'])} | {mstats(r['prev'])} | {scale} | {sig} | {fms:.2f} |")
        out.append("\nWhy steps have no metric length (pooled counts): " + ", ".join(
            f"{k} {sum(f['metric']['reasons'].get(k, 0) for f in folds)}"
            for k in sorted({k for f in folds for k in f["metric"]["reasons"]})) + ".")
    ms = np.mean([m["ms_per_step"] for m in folds])
    cms = np.mean([m["cpu_ms_per_step"] for m in folds])
    out.append(f"\n- odometry time per frame pair, local features already in memory: **{ms:.2f} ms wall**, "
               f"{cms:.2f} ms CPU (process time, all threads) (mean over folds; target <= 15 ms), one process "
               f"on {os.cpu_count()} cores shared with other jobs (see the load above).")
    out.append(f"- SIFT extraction (separately, {len(sample)} images decoded and detected, not cached): "
               f"**{extract_ms:.1f} ms per image**; reading the cached local features of the "
               f"{len(videos)} videos took {feat_load_s:.1f} s.")
    out.append("- camera calib s / sigma calib s: first computation per reference set, or a read from the cache "
               "(~0 s) when the same set was calibrated before.")
    out.append("\nIssue 11 prototype (OpenCV SIFT 600 keypoints, ratio 0.8, RANSAC, f 130-150 px) for comparison: "
               "dtheta mean abs error ~0.4°, median ~0.2°, p95 ~1.1° (videos 2, 4 partly; 6 whole: 0.37/0.20/1.06°), "
               "15-24 ms per frame pair including its own feature extraction.")
    atomic_write_text(args.out, "\n".join(out) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
