#!/usr/bin/env python3
"""Every tracker on top of every localizer, leave-one-video-out on EgoCart.

The trackers calibrate their measurement scales from calibration pairs (each reference
video localized against the other references). For the retrieval CNN that is cheap;
for the trained localizers it would mean 4 extra trainings per fold, so by default
they run with the trackers' documented default scales (``--calibrate-all`` to pay
for it). Models and features come from the cache the localizer benchmark filled.

usage: python evaluation/trackers_on_localizers.py [--data ../shared/egocart]
       [--localizers cnn,fisher,...] [--trackers none,tc,pf,smoother] [--calibrate-all]
"""
from __future__ import annotations

import argparse
import datetime
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchmark import machine  # noqa: E402
from localizers_benchmark import PAPER_NAMES, PAPER_TABLE_II, fold_measurements, modes_for  # noqa: E402

from carttrack.cache import atomic_write_text, default_cache_dir  # noqa: E402
from carttrack.data import load_dataset  # noqa: E402
from carttrack.experiment import FoldLocalization, evaluate_lovo, markdown_table  # noqa: E402
from carttrack.localizers.registry import REGRESSION_NAMES  # noqa: E402


PAPER_NOTE = ("The paper's column stays empty: EgoCart (ICPR 2018) Table II could not be looked up with the "
              "search tools available to this project (only the front matter of E. Spera's PhD thesis was "
              "reachable), and its test split differs from this leave-one-video-out protocol anyway. "
              "`+tc`: the paper's 4 m temporal constraint (retrieval only); `+pf` / `+smoother`: carttrack's "
              "trackers on the same top-10 candidates (regressors: one pose with its calibrated covariance).")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=HERE.parent.parent / "shared" / "egocart")
    ap.add_argument("--localizers", default="cnn,fisher,triplet,posenet-nn,posenet,svr-triplet,svr-posenet")
    ap.add_argument("--trackers", default="none,tc,pf,smoother")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--calibrate-all", action="store_true")
    ap.add_argument("--out", type=Path, default=HERE / "results_trackers_on_localizers.md")
    args = ap.parse_args(argv)
    ds = load_dataset(args.data)
    cache = args.cache or default_cache_dir()
    trackers = args.trackers.split(",")
    md = (f"# Every tracker on every localizer (EgoCart, leave-one-video-out)\n\n"
          f"- command: `python evaluation/trackers_on_localizers.py {' '.join(argv if argv is not None else sys.argv[1:])}`\n"
          f"- machine: {machine()}\n- date: {datetime.datetime.now().isoformat(timespec='seconds')}\n"
          f"- trackers calibrated from the reference videos: cnn{' and all others' if args.calibrate_all else ''}; "
          f"{'' if args.calibrate_all else 'the others use the default measurement scales of configs/*.toml'}\n"
          "- frames/s: the tracker alone on precomputed measurements (for a localizer row and a tc row: the "
          "localization's wall time stored with the cached fold measurements: query encoding on cached "
          "raw features plus the search or regression)\n"
          "- measurements: the per-fold cache of `evaluation/localizers_benchmark.py` (same frames, same "
          "candidates as results_localizers.md)\n\n")

    def cached_fold(lname, video, refs, with_tc):
        modes = modes_for(lname)
        ms, info = fold_measurements(lname, video, refs, cache, args.k, args.seed, modes)
        mode = modes[0]
        return FoldLocalization(ms[mode], float(info[f"{mode}_wall_s"]), ms.get("tc"),
                                float(info.get("tc_wall_s", 0.0)))

    summary = ["## One table: every localizer, its temporal-constraint variant and every tracker "
               "(all frames of the 5 folds pooled)\n",
               "| paper row | ours | mean pos (m) | median pos (m) | mean ori (deg) | median ori (deg) | > 2 m | "
               "paper (Table II) |", "|---|---|---|---|---|---|---|---|"]
    sections = ""
    for loc in args.localizers.split(","):
        t0 = time.perf_counter()
        # the 4 m constraint restricts a retrieval search: a regressor has none
        trk = [t for t in trackers if not (t == "tc" and loc in REGRESSION_NAMES)]
        ev = evaluate_lovo(ds, [loc], trk, args.k, cache, args.seed,
                           calibrate=True if args.calibrate_all else None, localize_fold=cached_fold)
        print(f"{loc}: {time.perf_counter() - t0:.0f} s", flush=True)
        sections += f"## {loc}: per video\n\n" + markdown_table(ev, f"{loc}+tc" if f"{loc}+tc" in ev.methods else None,
                                                             with_fps=True) + "\n"
        for m in ev.methods:
            st = ev.stats(m)
            paper = PAPER_TABLE_II.get(loc, {}).get(m, "n/a (not found)")
            summary.append(f"| {PAPER_NAMES.get(loc, loc) if m == loc else ''} | `{m}` | {st['pe_mean']:.3f} | "
                           f"{st['pe_median']:.3f} | {st['oe_mean']:.2f} | {st['oe_median']:.2f} | "
                           f"{st['frac_pe_over_2m']:.2%} | {paper} |")
        atomic_write_text(args.out, md + "\n".join(summary) + "\n\n" + sections)
    md += "\n".join(summary) + "\n\n" + PAPER_NOTE + "\n\n" + sections
    atomic_write_text(args.out, md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
