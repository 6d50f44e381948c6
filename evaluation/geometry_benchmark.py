#!/usr/bin/env python3
"""Geometric verification benchmark on the real EgoCart data (leave-one-video-out).

For every fold (one labelled video held out, the others the reference set) the cnn
localizer's top-K candidates are used twice, as they are and geometrically verified
(:mod:`carttrack.geometry`), and every tracker runs on both; the camera is calibrated on
the fold's reference videos and the measurement model on calibration pairs inside the
reference set (verified too where the query is). Also: the camera calibration of each
fold, the share of frames verified / refined, time per frame of local features,
matching and RANSAC (fresh, no cache), memory and disk of the local features.

usage: python evaluation/geometry_benchmark.py [--data DIR (default $CARTTRACK_DATA)] [--out evaluation]
       [--trackers none,tc,pf,smoother,fixedlag,ukf] [--localizers cnn] [--timing-frames 300]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from carttrack.benchmarking import add_common_options, command, data_path, machine, now
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.config import VerifyConfig
from carttrack.data import load_dataset
from carttrack.geometry.local_features import LocalFeatureSet, SiftExtractor
from carttrack.geometry.service import GeometricVerification
from carttrack.geometry.verification import Verifier
from carttrack.localizers.registry import make_localizer
from carttrack.measurement import Measurements
from carttrack.metrics import frame_errors
from carttrack.protocol import evaluate_lovo, reference_for
from carttrack.reports import markdown_table

HERE = Path(__file__).resolve().parent
VIDEOS = (0, 1, 2, 4, 6)


def camera_table(geo: GeometricVerification) -> str:
    rows = ["| reference videos (fold) | focal (px at 256x144) | yaw sign | lateral sign | pairs verified / matched | "
            "median yaw err (deg), other sign | median bearing err (deg), other sign |", "|---|---|---|---|---|---|---|"]
    for cam in geo._cameras.values():
        i = cam.info
        if not i.get("calibrated"):
            rows.append(f"| ? | {cam.focal_px:.1f} | {cam.yaw_sign} | {cam.lateral_sign} | not calibrated: "
                        f"{i.get('reason')} | | |")
            continue
        rows.append(f"| {','.join(map(str, i['videos']))} | {cam.focal_px:.2f} | {cam.yaw_sign:+d} | "
                    f"{cam.lateral_sign:+d} | {i['pairs_verified']} / {i['pairs_matched']} | "
                    f"{i['yaw_median_abs_err_deg']:.3f}, {i['yaw_median_abs_err_deg_other_sign']:.2f} | "
                    f"{i['bearing_median_abs_err_deg']:.2f}, {i['bearing_median_abs_err_deg_other_sign']:.2f} |")
    one = next(iter(geo._cameras.values()), None)
    grid = ""
    if one is not None and one.info.get("calibrated"):
        pairs = sorted(zip(one.info["focal_grid_px"], one.info["focal_grid_err_deg"]))
        grid = ("\nFocal-length search of the first fold (median |yaw error| in degrees per focal length): "
                + ", ".join(f"{f:.1f}: {e:.3f}" for f, e in pairs) + "\n")
    return "\n".join(rows) + "\n" + grid


def verification_stats(ds, geo, cache, k, videos) -> str:
    rows = ["| video | frames | with a verified candidate | refined from bearings | top-1 pos err raw -> verified (m) | "
            "top-1 ori err raw -> verified (deg) | refined frames: pos err raw -> refined (m) |",
            "|---|---|---|---|---|---|---|"]
    for v in videos:
        video, refs = ds.video(v), reference_for(ds, v)
        meas = make_localizer("cnn", cache, k=k).fit(refs).localize(video)
        vm = geo.verify(meas, video, refs)
        ev = vm.evidence
        pe0, oe0 = frame_errors(meas.best(), video)
        pe1, oe1 = frame_errors(vm.best(), video)
        r = ev.refined
        rows.append(f"| {v} | {len(vm)} | {100 * ev.verified.any(1).mean():.1f} % | {100 * r.mean():.1f} % | "
                    f"{pe0.mean():.3f} -> {pe1.mean():.3f} | {oe0.mean():.2f} -> {oe1.mean():.2f} | "
                    f"{pe0[r].mean():.3f} -> {pe1[r].mean():.3f} |")
    return "\n".join(rows) + "\n"


def _subset(meas: Measurements, n: int) -> Measurements:
    return Measurements(meas.names[:n], meas.t_s[:n], meas.pos_m[:n], meas.heading_rad[:n], meas.score[:n],
                        meas.valid[:n], None, meas.ref_index[:n], meas.source)


def timing(ds, geo: GeometricVerification, cache, k: int, n_frames: int) -> tuple[str, str]:
    """Fresh verification (no memo, no disk cache) of the first ``n_frames`` of video 6
    against its references' cached local features, for several matcher / RANSAC settings,
    and SIFT extraction time per image."""
    video, refs = ds.video(6), reference_for(ds, 6)
    meas = _subset(make_localizer("cnn", cache, k=k).fit(refs).localize(video), n_frames)
    cam = geo.camera(refs)
    qf = geo.store.video_features(video)
    q = LocalFeatureSet(qf.names[:n_frames], qf.offsets[:n_frames + 1], qf.keypoints_px, qf.descriptors)
    rf = geo.store.videos_features(refs)
    ex = SiftExtractor(geo.cfg.local_features)
    paths, names = video.image_paths[:n_frames], video.names[:n_frames]
    ex.extract(paths[:10], names[:10])
    t0 = time.perf_counter()
    ex.extract(paths, names)
    t_sift = (time.perf_counter() - t0) / n_frames
    rows = [f"| local features (SIFT, {geo.cfg.local_features.max_keypoints} keypoints, decode + detect + describe) "
            f"| {1000 * t_sift:.1f} ms/image | | | |"]
    base = geo.cfg.verify
    variants = [("default: matmul matching, USAC_FAST", base),
                ("cv2.BFMatcher knnMatch, USAC_FAST", replace(base, matcher="bf")),
                ("matmul, classic RANSAC", replace(base, ransac="ransac")),
                ("matmul, USAC_FAST, stop after 3 verified", replace(base, stop_after_verified=3))]
    acc_rows = []
    for label, vcfg in variants:
        ver = Verifier(vcfg, cam, None, geo.store.extractor.params)
        t0 = time.perf_counter()
        vm = ver.verify(meas, q, rf)
        total = (time.perf_counter() - t0) / n_frames
        tm = ver.timing
        rows.append(f"| verification of K = {min(vcfg.top_k, meas.k)}: {label} | {1000 * total:.1f} ms/frame | "
                    f"{1000 * tm['match_s'] / n_frames:.1f} | {1000 * tm['geometry_s'] / n_frames:.1f} | "
                    f"{tm['pairs'] / n_frames:.1f} |")
        gt = replace(video, names=video.names[:n_frames], frame=video.frame[:n_frames],
                     image_paths=video.image_paths[:n_frames], pos_m=video.pos_m[:n_frames],
                     heading_rad=video.heading_rad[:n_frames])
        pe, oe = frame_errors(vm.best(), gt)
        acc_rows.append(f"| {label} | {pe.mean():.3f} | {np.median(pe):.3f} | {oe.mean():.2f} | "
                        f"{100 * vm.evidence.verified.any(1).mean():.1f} % |")
    head = ("| stage | total | matching (ms/frame) | essential matrix + pose (ms/frame) | pairs/frame |\n"
            "|---|---|---|---|---|\n")
    acc = ("| setting | top-1 mean pos (m) | median pos (m) | mean ori (deg) | frames with a verified candidate |\n"
           "|---|---|---|---|---|\n")
    return head + "\n".join(rows) + "\n", acc + "\n".join(acc_rows) + "\n"


def storage(ds, geo: GeometricVerification) -> str:
    n_frames, disk, mem, kps = 0, 0, 0, 0
    for v in VIDEOS:
        video = ds.video(v)
        fs = geo.store.video_features(video)
        key = geo.store.key(video.image_paths, video.names)
        path = geo.store.folder() / f"{key}.npz"
        disk += path.stat().st_size if path.is_file() else 0
        mem += fs.nbytes
        n_frames += len(fs)
        kps += int(fs.offsets[-1])
    return (f"| labelled frames | keypoints per frame (mean) | disk per 1,000 frames | memory per 1,000 frames |\n"
            f"|---|---|---|---|\n| {n_frames} | {kps / n_frames:.0f} | {disk / n_frames * 1000 / 2 ** 20:.1f} MiB | "
            f"{mem / n_frames * 1000 / 2 ** 20:.1f} MiB |\n\nFormat: per image set one `.npz` (uncompressed): "
            f"float32 keypoint (x, y), uint8 SIFT descriptors (128 B), int64 offsets; {disk / 2 ** 20:.0f} MiB on "
            f"disk for the {n_frames} labelled frames.\n")


def targets(ev, loc: str) -> str:
    v = f"{loc}+verify"
    sm, nn = ev.stats(f"{v}+smoother"), ev.stats(v)
    worst = max(ev.stats(f"{v}+smoother", vid).pos_max_m for vid in ev.videos)
    checks = [
        (f"{loc} + smoother mean position error <= 0.30 m", sm.pos_mean_m, 0.30, "m"),
        (f"{loc} + smoother median position error <= 0.22 m", sm.pos_median_m, 0.22, "m"),
        (f"{loc} + smoother mean orientation error <= 4.0 deg", sm.ori_mean_deg, 4.0, "deg"),
        (f"{loc} + smoother: no video with a frame off by > 3 m (worst max)", worst, 3.0, "m"),
        (f"{loc}, no tracker: mean orientation error <= 6 deg", nn.ori_mean_deg, 6.0, "deg"),
        (f"{loc}, no tracker: frames off by > 2 m <= 3 %", 100 * nn.frac_pos_over_2m, 3.0, "%"),
    ]
    rows = ["| target | verified | unverified (same run) | met? |", "|---|---|---|---|"]
    unv = {0: ev.stats(f"{loc}+smoother").pos_mean_m, 1: ev.stats(f"{loc}+smoother").pos_median_m,
           2: ev.stats(f"{loc}+smoother").ori_mean_deg,
           3: max(ev.stats(f"{loc}+smoother", vid).pos_max_m for vid in ev.videos),
           4: ev.stats(loc).ori_mean_deg, 5: 100 * ev.stats(loc).frac_pos_over_2m}
    for i, (label, val, goal, unit) in enumerate(checks):
        met = val <= goal
        rows.append(f"| {label} | {val:.3f} {unit} | {unv[i]:.3f} {unit} | "
                    f"{'yes' if met else f'MISSED by {val - goal:.3f} {unit}'} |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_options(ap, HERE)
    ap.add_argument("--localizers", default="cnn")
    ap.add_argument("--timing-frames", type=int, default=300)
    ap.add_argument("--videos", default=",".join(map(str, VIDEOS)), help="held-out videos (default: all five)")
    ap.add_argument("--out-name", default="results_geometry.md")
    ap.add_argument("--timing-only", action="store_true",
                    help="only the time-per-frame section (on a quiet machine), into results_geometry_timing.md")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    cache = args.cache or default_cache_dir()
    ds = load_dataset(data_path(ap, args))
    started = now()
    load0 = os.getloadavg()
    geo = GeometricVerification(VerifyConfig(), cache, seed=args.seed)
    command_line = f"- command: `{command('geometry_benchmark.py', argv)}`\n"
    if args.timing_only:
        t_md, acc_md = timing(ds, geo, cache, args.k, args.timing_frames)
        md = ("# Geometric verification: time per frame\n\n" + command_line +
              f"- machine: {machine()}; load average {load0[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end\n"
              f"- date: {started}\n\n"
              f"First {args.timing_frames} frames of video 6 against its references, fresh verifier (no memo, no "
              "cache), references' local features precomputed, 1 OpenCV thread.\n\n" + t_md +
              "\nAccuracy of the top-1 verified candidate on the same frames, per setting:\n\n" + acc_md)
        out = atomic_write_text(args.out / "results_geometry_timing.md", md)
        print(md)
        print(f"written {out}")
        return 0
    trackers = [t for t in args.trackers.split(",") if t]
    locs = [x for x in args.localizers.split(",") if x]
    t0 = time.perf_counter()
    videos = [int(v) for v in args.videos.split(",")]
    ev = evaluate_lovo(ds, locs, trackers, args.k, cache, args.seed, videos=videos, verify="both",
                       geometry=geo)
    t_eval = time.perf_counter() - t0
    tm = geo.timing
    t_md, acc_md = timing(ds, geo, cache, args.k, args.timing_frames)
    md = ("# Geometric verification of the retrieval candidates\n\n" + command_line +
          f"- data: {args.data}; leave-one-video-out over videos {','.join(map(str, videos))}\n"
          f"- machine: {machine()}; SHARED with other jobs (load average {load0[0]:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end, on 2 cores): absolute timings are inflated, compare rows of "
          f"one table\n- date: {started}\n"
          f"- evaluation wall time: {t_eval:.0f} s (verification of {tm.get('pairs', 0):.0f} new image pairs over "
          f"{tm.get('frames', 0):.0f} frame passes, query and calibration pairs; cached pairs reused)\n"
          f"- localizers: {', '.join(locs)} (top-{args.k}); `LOC` = as retrieved, `LOC+verify` = geometrically "
          "verified; every tracker consumes the same measurements of the same frames\n\n"
          "## What was calibrated on what\n\n"
          "- Camera (focal length, yaw and lateral sign conventions): per fold, on frame pairs 1-4 frames apart "
          "inside the fold's reference videos (the held-out video is never used).\n"
          "- Measurement model (position/heading scales, softmax temperature, rank decay, the inlier-count gain "
          "and refined-pose logit of the candidate weights, the inlier-probability logistic incl. its slope on "
          "the inlier count): per fold, on calibration pairs = each reference video localized (and, for "
          "`+verify`, verified) against the other reference videos (leave-one-video-out inside the reference set).\n"
          "- Verification thresholds (`configs/verify.toml`): fixed defaults, not tuned on the held-out videos.\n\n"
          "## Targets (pooled over the five folds)\n\n" + targets(ev, locs[0]) +
          "\n## Errors per video and pooled\n\n" + markdown_table(ev, with_fps=True) +
          "\nframes/s: the tracker alone on precomputed measurements.\n"
          "\n## Camera calibration per fold\n\n" + camera_table(geo) +
          "\n## Verification per held-out video (top-1 candidate before and after)\n\n"
          + verification_stats(ds, geo, cache, args.k, videos) +
          f"\n## Time per frame (first {args.timing_frames} frames of video 6, fresh verifier: no memo, no cache; "
          "references' local features precomputed; 1 OpenCV thread)\n\n" + t_md +
          "\nAccuracy of the top-1 verified candidate on the same frames, per setting:\n\n" + acc_md +
          "\n## Memory and disk of the local features\n\n" + storage(ds, geo))
    out = atomic_write_text(args.out / args.out_name, md)
    print(md)
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
