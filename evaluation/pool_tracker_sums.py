"""Pool the per-fold error sums of several ``regression_tracker_check.py --out`` files.

    python evaluation/pool_tracker_sums.py trk_posenet_0.json trk_posenet_1246.json

Folds run by separate invocations (other localizer options) pool exactly: for every key
(``raw``, ``mcd/smoother``, ...) the frame-weighted mean position and orientation error
over every fold of every file. A fold given twice for a key, a file of another localizer,
or a key missing from some file is an error (the pool would not be the folds it names).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def pool(files: list[Path]) -> tuple[str, dict[str, tuple[int, float, float, list[str]]]]:
    """(localizer, {key: (frames, mean pe m, mean oe deg, folds)})."""
    per_key: dict[str, dict[str, list]] = {}
    localizer = None
    keys = None
    for f in files:
        try:
            doc = json.loads(Path(f).read_text())
            loc, sums = doc["localizer"], doc["sums"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{f}: not a regression_tracker_check.py --out file ({type(e).__name__}: {e})") from None
        if localizer is not None and loc != localizer:
            raise ValueError(f"{f}: localizer {loc!r}, the other files are {localizer!r}")
        if keys is not None and set(sums) != keys:
            raise ValueError(f"{f}: keys {sorted(sums)} differ from the first file's {sorted(keys)}")
        localizer, keys = loc, set(sums)
        for key, per in sums.items():
            t = per_key.setdefault(key, {})
            for vid, row in per.items():
                if vid in t:
                    raise ValueError(f"{f}: fold {vid} of {key!r} already given by an earlier file")
                t[vid] = row
    out = {}
    for key, per in per_key.items():
        n = sum(r[0] for r in per.values())
        out[key] = (n, sum(r[1] for r in per.values()) / n, sum(r[2] for r in per.values()) / n,
                    sorted(per, key=int))
    return localizer, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", type=Path, nargs="+")
    a = ap.parse_args(argv)
    try:
        localizer, out = pool(a.files)
    except ValueError as e:
        ap.error(str(e))
    print(f"{localizer}:")
    for key, (n, pe, oe, folds) in out.items():
        print(f"  {key:>22}: {pe:.2f} m {oe:.1f} deg ({n} frames, folds {', '.join(folds)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
