#!/usr/bin/env python3
"""Every tracker on top of every localizer, leave-one-video-out on EgoCart.

The trackers calibrate their measurement scales from calibration pairs (each reference
video localized against the other references). For the retrieval CNN that is cheap;
for the trained localizers it would mean 4 extra trainings per fold, so by default
they run with the trackers' documented default scales (``--calibrate-all`` to pay
for it). Models and features come from the cache the localizer benchmark filled.

usage: python evaluation/trackers_on_localizers.py [--data DIR (default $CARTTRACK_DATA)]
       [--localizers cnn,fisher,...] [--trackers none,tc,pf,smoother] [--calibrate-all]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from carttrack.benchmarking import add_common_options, command, data_path, machine, now
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.paper import PAPER_NAMES, PAPER_TABLE_II
from carttrack.protocol import FoldLocalizer, evaluate_lovo
from carttrack.reports import markdown_table

HERE = Path(__file__).resolve().parent

PAPER_NOTE = ("The paper's column: Table II of `../shared/egocart/PAPER.md` (`carttrack.paper`), per frame on the "
              "paper's own test split, not this leave-one-video-out protocol: set beside ours, not compared frame for "
              "frame; the paper has no tracker rows (`n/a`). `+tc`: the paper's 4 m temporal constraint (retrieval "
              "only); `+pf` / `+smoother`: carttrack's trackers on the same top-10 candidates (regressors: one pose "
              "with its calibrated covariance, per frame by default: `results_regression_cov.md`).")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_options(ap, HERE / "results_trackers_on_localizers.md", default_trackers="none,tc,pf,smoother")
    ap.add_argument("--localizers", default="cnn,fisher,triplet,posenet-nn,posenet,svr-triplet,svr-posenet")
    ap.add_argument("--calibrate-all", action="store_true")
    args = ap.parse_args(argv)
    ds = load_dataset(data_path(ap, args))
    cache = args.cache or default_cache_dir()
    trackers = args.trackers.split(",")
    md = (f"# Every tracker on every localizer (EgoCart, leave-one-video-out)\n\n"
          f"- command: `{command('trackers_on_localizers.py', argv)}`\n"
          f"- machine: {machine()}\n- date: {now()}\n"
          f"- trackers calibrated from the reference videos: cnn{' and all others' if args.calibrate_all else ''}; "
          f"{'' if args.calibrate_all else 'the others use the default measurement scales of configs/*.toml'}\n"
          "- frames/s: the tracker alone on precomputed measurements (for a localizer row and a tc row: the "
          "localization's wall time stored with the cached fold measurements: query encoding on cached "
          "raw features plus the search or regression)\n"
          "- measurements: the per-fold cache of `evaluation/localizers_benchmark.py` (same frames, same "
          "candidates as results_localizers.md)\n\n")

    folds = FoldLocalizer(cache, args.k, args.seed, persist=True)

    summary = ["## One table: every localizer, its temporal-constraint variant and every tracker "
               "(all frames of the 5 folds pooled)\n",
               "| paper row | ours | mean pos (m) | median pos (m) | mean ori (deg) | median ori (deg) | > 2 m | "
               "paper (Table II) |", "|---|---|---|---|---|---|---|---|"]
    sections = ""
    for loc in args.localizers.split(","):
        t0 = time.perf_counter()
        # tc on a regressor is skipped (and listed) by evaluate_lovo
        ev = evaluate_lovo(ds, [loc], trackers, args.k, cache, args.seed,
                           calibrate=True if args.calibrate_all else None, fold_localizer=folds)
        print(f"{loc}: {time.perf_counter() - t0:.0f} s", flush=True)
        sections += f"## {loc}: per video\n\n" + markdown_table(ev, f"{loc}+tc" if f"{loc}+tc" in ev.methods else None,
                                                             with_fps=True) + "\n"
        for m in ev.methods:
            st = ev.stats(m)
            paper = PAPER_TABLE_II.get(m, "n/a")
            summary.append(f"| {PAPER_NAMES.get(loc, loc) if m == loc else ''} | `{m}` | {st.pos_mean_m:.3f} | "
                           f"{st.pos_median_m:.3f} | {st.ori_mean_deg:.2f} | {st.ori_median_deg:.2f} | "
                           f"{st.frac_pos_over_2m:.2%} | {paper} |")
        atomic_write_text(args.out, md + "\n".join(summary) + "\n\n" + sections)
    md += "\n".join(summary) + "\n\n" + PAPER_NOTE + "\n\n" + sections
    atomic_write_text(args.out, md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
