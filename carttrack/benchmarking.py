"""What the benchmark scripts under ``evaluation/`` share: their common options and the
header lines of a results file (command, machine, date, load). The scripts only parse
their arguments and call the package."""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
from pathlib import Path

from .cli import DATA_ENV


def machine() -> str:
    """CPU model, CPU count, memory and Python version of this machine, in one line."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                cpu = line.split(":", 1)[1].strip()
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 30
    return f"{cpu}, {os.cpu_count()} CPUs, {mem:.0f} GiB RAM, Python {platform.python_version()}"


def command(script: str, argv=None) -> str:
    """The command line of a results file: ``python evaluation/SCRIPT ARGS``."""
    return f"python evaluation/{script} {' '.join(sys.argv[1:] if argv is None else argv)}".strip()


def now() -> str:
    return datetime.datetime.now().isoformat(timespec="seconds")


def load() -> str:
    return "load average " + ", ".join(f"{x:.1f}" for x in os.getloadavg())


def add_common_options(ap: argparse.ArgumentParser, out: Path, trackers: bool = True,
                       default_trackers: str | None = None) -> None:
    """``--data`` (default ``$CARTTRACK_DATA``), ``--out``, ``--k``, ``--seed``, ``--cache``
    and, with ``trackers``, ``--trackers`` (the ``--tracker`` options of
    :mod:`carttrack.methods`, comma-separated)."""
    from .methods import TRACKER_OPTIONS
    ap.add_argument("--data", type=Path, default=Path(os.environ[DATA_ENV]) if os.environ.get(DATA_ENV) else None,
                    help=f"EgoCart-style dataset folder (default: ${DATA_ENV})")
    ap.add_argument("--out", type=Path, default=out, help=f"results file or folder (default: {out})")
    if trackers:
        ap.add_argument("--trackers", default=default_trackers or ",".join(TRACKER_OPTIONS),
                        help=f"comma-separated, from {','.join(TRACKER_OPTIONS)}")
    ap.add_argument("--k", type=int, default=10, help="candidates per frame (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=None,
                    help="cache folder (default: $CARTTRACK_CACHE or the user's cache directory)")


def data_path(ap: argparse.ArgumentParser, args) -> Path:
    """``args.data``, or the parser's error when neither ``--data`` nor ``$CARTTRACK_DATA`` is given."""
    if args.data is None:
        ap.error(f"no dataset: give --data DIR or set {DATA_ENV}")
    return args.data


def speed_sequence(ds, cache, k: int):
    """The ~5,000-frame speed sequence: videos 4 then 0 (60 s apart), each localized
    against its own references (leave-one-video-out); None without those videos."""
    import numpy as np

    from .localizers.registry import make_localizer
    from .measurement import Measurements
    from .protocol import reference_for
    parts = []
    t_off = 0.0
    for vid in [v for v in (4, 0) if v in ds.videos][:2]:
        loc = make_localizer("cnn", cache, k=k).fit(reference_for(ds, vid))
        m = loc.localize(ds.video(vid))
        parts.append((m, t_off))
        t_off += m.t_s[-1] + 60.0
    if not parts:
        return None
    return Measurements(tuple(n for m, _ in parts for n in m.names), np.concatenate([m.t_s + o for m, o in parts]),
                        np.concatenate([m.pos_m for m, _ in parts]), np.concatenate([m.heading_rad for m, _ in parts]),
                        np.concatenate([m.score for m, _ in parts]), np.concatenate([m.valid for m, _ in parts]),
                        source=parts[0][0].source)
