#!/usr/bin/env python3
"""The carttrack benchmark on the real EgoCart data (leave-one-video-out).

Reproduces: Table I (lower bound, Eq. 1), the per-video / overall error table of every
tracker on the same retrieval measurements (ratios to the 4 m temporal constraint),
the Fig. 5-style plot, trajectory plots, the time per frame of feature extraction and of
retrieval, each tracker's frames per second, the reference-index memory, and the
plausibility (implied speed) of the estimates on the unlabelled test videos.

usage: python evaluation/benchmark.py [--data DIR (default $CARTTRACK_DATA)] [--out evaluation]
       [--trackers none,tc,...] [--k 10] [--cache DIR] [--timing-images 256]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


from carttrack.benchmarking import add_common_options, command, data_path, machine, now, speed_sequence
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.features import EfficientNetLite0
from carttrack.localizers.registry import make_localizer
from carttrack.localizers.retrieval import DEFAULT_INDEX, DEFAULT_RESCORE
from carttrack.methods import TC_OPTION, Method, search
from carttrack.metrics import implausible_speed_fraction
from carttrack.protocol import evaluate_lovo, reference_for, store_context
from carttrack.reports import (coverage_markdown, coverage_rows, lower_bound_markdown, markdown_table,
                               paper_table_ii_markdown, write_reports)
from carttrack.trackers import make_tracker

HERE = Path(__file__).resolve().parent


def timing(ds, cache, n_images: int, k: int) -> str:
    import torch
    v = ds.video(ds.labelled_ids[0])
    ex = EfficientNetLite0(cache_dir=cache)
    ex.extract(v.image_paths[:8], v.names[:8])  # load the model, warm up
    t0 = time.perf_counter()
    ex.extract(v.image_paths[:n_images], v.names[:n_images])
    t_feat = (time.perf_counter() - t0) / n_images
    q = ds.video(4) if 4 in ds.videos else v
    loc = make_localizer("cnn", cache, k=k).fit(reference_for(ds, q.video_id))
    feats = loc.query_features(q)
    t0 = time.perf_counter()
    loc.index.top_k(feats, k)
    t_ret = (time.perf_counter() - t0) / len(feats)
    t0 = time.perf_counter()
    search(loc, q, "tc")
    t_tc = (time.perf_counter() - t0) / len(feats)
    threads = ex.threads if ex.backend == "onnx" else torch.get_num_threads()
    return (f"| feature extraction (EfficientNet-Lite0 on {ex.backend}, batch {ex.batch_size}, {n_images} images, "
            f"{threads} threads) | {1000 * t_feat:.1f} ms/frame |\n"
            f"| top-{k} retrieval, {len(loc.index)} references, video {q.video_id} | {1000 * t_ret:.3f} ms/frame |\n"
            f"| 4 m temporal-constraint retrieval | {1000 * t_tc:.3f} ms/frame |\n"
            f"| reference index memory ({len(loc.index)} references, index {loc.index_spec.name}, + poses) | "
            f"{loc.index.nbytes / 2 ** 20:.1f} MiB |\n")


def plausibility(ds, cache, trackers, k: int, seed: int) -> str:
    rows = ["| video | method | frames | share of steps faster than 2 m/s |", "|---|---|---|---|"]
    refs = [ds.video(v) for v in ds.labelled_ids]
    loc = make_localizer("cnn", cache, k=k).fit(refs)
    ctx = None
    for vid in ds.blind_ids:
        video = ds.video(vid)
        searched = {}
        for t in trackers:
            method = Method.from_option("cnn", t)
            if method.search not in searched:
                searched[method.search] = search(loc, video, method.search)
            if method.tracks:
                ctx = ctx or store_context("cnn", refs, cache, k, seed)
            traj = make_tracker(method.tracker, ctx if method.tracks else None).track(searched[method.search])
            name = method.name()
            rows.append(f"| {vid} | {name} | {len(traj)} | {100 * implausible_speed_fraction(traj, 2.0):.2f} % |")
    return "\n".join(rows) + "\n"


def targets(ev, ds, cache, k: int, seed: int, trackers) -> str:
    """The tracker issue's targets, checked on this run's numbers (per video and overall)."""
    probs = [t for t in trackers if Method.from_option("cnn", t).tracks]
    tc = Method.from_option("cnn", TC_OPTION).name()
    if TC_OPTION not in trackers or not probs:
        return ""
    out = ["| tracker | video | mean pos / tc (target <= 0.6) | max pos m (target <= 3) | mean ori deg (target < 4) |",
           "|---|---|---|---|---|"]
    for t in probs:
        m = f"cnn+{t}"
        for v in ev.videos + [None]:
            s, b = ev.stats(m, v), ev.stats(tc, v)
            r = s.pos_mean_m / b.pos_mean_m
            out.append(f"| {t} | {'all' if v is None else v} | {r:.2f} {'ok' if r <= 0.6 else 'MISSED'} | "
                       f"{s.pos_max_m:.2f} {'ok' if s.pos_max_m <= 3 else 'MISSED'} | "
                       f"{s.ori_mean_deg:.2f} {'ok' if s.ori_mean_deg < 4 else 'MISSED'} |")
    # speed on one ~5,000-frame sequence: videos 4 and 0, each localized against its own references
    cat = speed_sequence(ds, cache, k)
    if cat is not None:
        ctx = store_context("cnn", [ds.video(v) for v in ds.labelled_ids], cache, k, seed)
        out.append(f"\nSpeed on one {len(cat)}-frame sequence (videos 4 then 0, 60 s apart), measurements precomputed:\n")
        out.append("| tracker | seconds | frames/s | target |\n|---|---|---|---|")
        for t in probs:
            tr = make_tracker(t, ctx)
            t0 = time.perf_counter()
            tr.track(cat)
            secs = time.perf_counter() - t0
            goal = {"pf": ("1,000 frames/s", len(cat) / secs >= 1000), "smoother": ("5,000 frames < 5 s", secs * 5000 / len(cat) < 5)}.get(t)
            out.append(f"| {t} | {secs:.2f} | {len(cat) / secs:.0f} | "
                       f"{'-' if goal is None else goal[0] + (' ok' if goal[1] else ' MISSED')} |")
    return "\n".join(out) + "\n"


def versus_top1(ev, trackers) -> str:
    """Per video and pooled: does each tracker beat per-frame 1-NN (mean position and
    mean orientation error)? Computed from this run's numbers."""
    rows = ["| tracker | video | mean pos: tracker / 1-NN (m) | mean ori: tracker / 1-NN (deg) | beats 1-NN in pos | in ori |",
            "|---|---|---|---|---|---|"]
    for t in trackers:
        method = Method.from_option("cnn", t)
        if not method.tracks:
            continue
        for v in [*ev.videos, None]:
            a, b = ev.stats(method.name(), v), ev.stats("cnn", v)
            rows.append(f"| {t} | {'all' if v is None else v} | {a.pos_mean_m:.3f} / {b.pos_mean_m:.3f} | "
                        f"{a.ori_mean_deg:.2f} / {b.ori_mean_deg:.2f} | "
                        f"{'yes' if a.pos_mean_m < b.pos_mean_m else 'NO'} | "
                        f"{'yes' if a.ori_mean_deg < b.ori_mean_deg else 'NO'} |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_options(ap, HERE)
    ap.add_argument("--timing-images", type=int, default=256)
    ap.add_argument("--synthetic", action="store_true",
                    help="run on the built-in synthetic store (default size) instead of --data")
    args = ap.parse_args(argv)
    cache = args.cache or default_cache_dir()
    trackers = [t for t in args.trackers.split(",") if t]
    suffix = ""
    if args.synthetic:
        from carttrack.synthetic import SyntheticConfig, ensure_synthetic_store
        args.data = ensure_synthetic_store(cache, SyntheticConfig(seed=args.seed), progress=False)
        suffix = "_synthetic"
    ds = load_dataset(data_path(ap, args))
    started = now()
    t0 = time.perf_counter()
    ev = evaluate_lovo(ds, ["cnn"], trackers, args.k, cache, args.seed, progress=False)
    t_eval = time.perf_counter() - t0
    title = "built-in synthetic store" if args.synthetic else "EgoCart"
    header = (f"# carttrack benchmark: {title}, leave-one-video-out\n\n"
              f"- command: `{command('benchmark.py', argv)}`\n"
              f"- data: {args.data} (labelled videos {','.join(map(str, ds.labelled_ids))}; "
              f"unlabelled {','.join(map(str, ds.blind_ids))})\n"
              f"- machine: {machine()}\n- date: {started}\n"
              f"- localizer: 1-NN retrieval on EfficientNet-Lite0 global features (ONNX Runtime; the default "
              f"`{DEFAULT_INDEX}` index, its best {DEFAULT_RESCORE} candidates re-scored exactly; top-{args.k} candidates), "
              "geometrically verified (the default of `run` and `evaluate`; `evaluation/geometry_benchmark.py` "
              "compares verification on and off); the trackers with visual odometry between consecutive frames "
              "(the default; `evaluation/odometry_tracking_benchmark.py` compares it on and off); every tracker "
              "consumes the same measurements of the same frames\n"
              f"- evaluation wall time (features cached): {t_eval:.0f} s\n\n")
    out_dir = args.out / f"benchmark_artifacts{suffix}"
    baseline = Method.from_option("cnn", TC_OPTION).name() if TC_OPTION in trackers else None
    write_reports(ev, out_dir, baseline, header)
    md = header
    md += "## Errors per video and overall (all frames pooled)\n\n"
    md += markdown_table(ev, baseline, with_fps=True)
    md += ("\nframes/s: the tracker alone on precomputed measurements (for `cnn` and `cnn+tc`: the "
           "retrieval itself on cached features).\n")
    if coverage_rows(ev):
        md += ("\n## Uncertainty: coverage of the 68 % / 95 % position ellipses and heading intervals, mean NEES "
               "(nominal 2 / 1), after the covariance calibration (fitted per fold on the reference videos only; "
               "`evaluation/uncertainty_benchmark.py` has the fits and the diagnostics)\n\n" + coverage_markdown(ev))
        md += "\nBefore (the trackers' own covariance):\n\n" + coverage_markdown(ev, raw=True)
    if args.synthetic:
        md += ("\n## Does the tracker beat per-frame 1-NN on every labelled video? (the synthetic store's "
               "criterion; the default tracker of `carttrack run` is the smoother)\n\n" + versus_top1(ev, trackers))
    md += "\n## Table II of the paper next to ours\n\n" + paper_table_ii_markdown(ev)
    md += "\n## Table I: lower bound (optimal nearest neighbour; d = alpha*d_p[m] + (1-alpha)*d_o[rad])\n\n"
    md += lower_bound_markdown(ev)
    if not args.synthetic:
        md += "\n## Targets of the tracker issue, checked on this run\n\n" + targets(ev, ds, cache, args.k, args.seed, trackers)
        notes = HERE / "analysis.md"
        if notes.is_file():
            md += "\n" + notes.read_text()
    md += "\n## Speed and memory (localizer)\n\n| what | measured |\n|---|---|\n"
    md += timing(ds, cache, args.timing_images, args.k)
    if ds.blind_ids and not args.synthetic:
        try:
            md += "\n## Plausibility on the unlabelled test videos\n\n" + plausibility(ds, cache, trackers, args.k,
                                                                                       args.seed)
        except ImportError:
            pass
    md += (f"\n## Plots\n\n- `benchmark_artifacts{suffix}/fig5.png`: mean position error against mean orientation "
           f"error per method with the lower-bound curve\n- `benchmark_artifacts{suffix}/trajectories_videoN.png` (95 % "
           f"ellipses of every 30th frame)\n- `benchmark_artifacts{suffix}/reliability.png`: expected against observed "
           "coverage of the ellipses and intervals\n")
    atomic_write_text(args.out / f"results{suffix}.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
