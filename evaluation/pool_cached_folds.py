"""One localizer report from folds benchmarked by separate invocations (other options).

    nice python evaluation/pool_cached_folds.py --data /work/shared/egocart \
        --localizers posenet,svr-posenet \
        --group 0 '{"finetune_from": 15, "hidden": 512, "epochs": 5, "betas": [125, 62.5]}' \
        --group 1,2,4,6 '{"finetune_from": 15, "hidden": 512, "epochs": 5, "betas": [62.5]}' \
        --out evaluation/results_posenet_benchmark.md

Each ``--group VIDEOS OPTIONS`` names test videos and the localizer options
(``localizers_benchmark.py --option``, as one JSON object) their folds were run with. Only
the measurement cache of ``localizers_benchmark.py`` is read (``FoldLocalizer(persist=True)``):
a fold that is not cached is an error naming the fold and the command that computes it;
nothing is trained here. The report is ``localizers_benchmark.py``'s, every frame pooled,
with the options of each group in its header.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from carttrack.benchmarking import command
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.localizers.registry import LOCALIZER_NAMES
from carttrack.metrics import frame_errors
from carttrack.protocol import FoldLocalizer, lovo_folds, searches_for

sys.path.insert(0, str(Path(__file__).resolve().parent))
import localizers_benchmark as lb  # noqa: E402  (the report of the benchmark)


class NotCached(Exception):
    pass


def pooled_results(data: Path, names: list[str], groups: list[tuple[list[int], dict]], cache_dir: Path,
                   k: int = 10, seed: int = 0, feature_timing: bool = True) -> dict:
    """``localizers_benchmark.run_benchmark``'s results dict, from cached folds only."""
    ds = load_dataset(data)
    seen = [v for vids, _ in groups for v in vids]
    dup = sorted({v for v in seen if seen.count(v) > 1})
    if dup:
        raise ValueError(f"test video(s) {dup} in more than one --group")
    results = {}
    for name in names:
        per_mode: dict[str, dict] = {}
        infos = {}
        for vids, opts in groups:
            folds = FoldLocalizer(cache_dir, k, seed, persist=True, **opts)
            for test, refs in lovo_folds(ds, vids):
                loc = folds._new(name)
                paths = folds._paths(name, loc, test, refs)
                modes = [lb.mode_of(name, how) for how in searches_for(name)]
                missing = [str(paths[m]) for m in modes if not paths[m].is_file()] + (
                    [] if paths["info"].is_file() else [str(paths["info"])])
                if missing:
                    raise NotCached(
                        f"{name}, test video {test.video_id}, options {json.dumps(opts)}: not in the measurement "
                        f"cache ({missing[0]}); run evaluation/localizers_benchmark.py --localizers {name} "
                        f"--videos {test.video_id} with these options first")
                searched = folds.localize_all(name, test, refs)
                assert not any(f.fresh for f in searched.values())
                infos[test.video_id] = {**next(iter(searched.values())).info, "options": opts}
                for how, f in searched.items():
                    per_mode.setdefault(lb.mode_of(name, how), {})[test.video_id] = frame_errors(
                        f.measurements.best(), test)
        kind = "dsift" if name == "fisher" else "cnn"
        feat = (lb.feature_ms_per_frame(name, ds.video(ds.labelled_ids[0])) if feature_timing else
                {"cpu_ms": np.nan, "wall_ms": np.nan, "cpu_ms_slowest": np.nan, "what": f"{kind} (not timed)",
                 "n": 0, "repeats": 0})
        results[name] = {"errors": per_mode, "info": infos, "feature": feat}
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--localizers", required=True, help=f"comma-separated, from {', '.join(LOCALIZER_NAMES)}")
    ap.add_argument("--group", nargs=2, action="append", required=True, metavar=("VIDEOS", "OPTIONS_JSON"))
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-feature-timing", action="store_true", help="skip timing the CNN forward")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    names = [n.strip() for n in a.localizers.split(",") if n.strip()]
    bad = [n for n in names if n not in LOCALIZER_NAMES]
    if bad:
        ap.error(f"unknown localizer(s) {', '.join(bad)}")
    groups = []
    for vids, opts in a.group:
        try:
            videos = [int(v) for v in vids.split(",") if v.strip()]
        except ValueError:
            ap.error(f"--group {vids!r}: expected comma-separated video ids")
        try:
            o = json.loads(opts)
        except json.JSONDecodeError:
            ap.error(f"--group {vids} {opts!r}: OPTIONS is not JSON")
        if not isinstance(o, dict):
            ap.error(f"--group {vids} {opts!r}: OPTIONS must be a JSON object")
        groups.append((videos, o))
    ds_ids = load_dataset(a.data).labelled_ids
    unknown = [v for vids, _ in groups for v in vids if v not in ds_ids]
    if unknown:
        ap.error(f"--group: {unknown} not labelled videos of {a.data} (labelled: {list(ds_ids)})")
    cache = a.cache or default_cache_dir()
    try:
        results = pooled_results(a.data, names, groups, cache, a.k, a.seed, not a.no_feature_timing)
    except (NotCached, ValueError) as e:
        ap.error(str(e))
    ds = load_dataset(a.data)
    n_folds = sum(len(r["info"]) for r in results.values())
    report = lb.render(results, ds, command("pool_cached_folds.py", [shlex.quote(x) for x in (sys.argv[1:] if argv is None else argv)]), cache, a.k, a.seed, (0, n_folds))
    head = "\n".join(f"- options of test video(s) {', '.join(map(str, v))}: `{json.dumps(o)}`" for v, o in groups)
    report = report.replace("\n\n## Overall", f"\n{head}\n\n## Overall", 1)
    atomic_write_text(a.out, report)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
