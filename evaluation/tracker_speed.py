#!/usr/bin/env python3
"""Tracker speed, long sequences and accuracy before / after a change.

1. Frames per second of every tracker on the benchmark's ~5,000-frame speed sequence
   (real videos 4 then 0, each localized against its own references; see
   ``benchmark.speed_sequence``), for this checkout and, with ``--baseline DIR``, for
   another checkout of carttrack (e.g. ``git worktree add /tmp/base 4c90640``), run in
   alternating subprocesses on the same measurements, ``--repeats`` times; medians.
2. Long sequences: ``carttrack smooth`` on the straight-line sequence of issue 12
   (one candidate per frame, 3 fps) of each length in ``--lengths``, per tracker, each
   in its own process: wall time and peak memory (``/usr/bin/time``), exit status.
3. Accuracy: the error tables of two ``benchmark.py`` results files (``--accuracy
   BEFORE AFTER``, and ``--synthetic-accuracy BEFORE AFTER``) side by side.
4. Leave-one-video-out accuracy of a checkout (``--lovo-run PREFIX``, the checkout
   ``--code``): the exact per-video and pooled means on the real data with verification
   off and on, and on the synthetic store; ``--lovo-compare BEFORE AFTER`` puts two such
   runs side by side with the verdict of the accuracy rule for result-changing speed-ups
   (:data:`RULE_POOLED_POS_M` and the two after it).

usage: python evaluation/tracker_speed.py [--data DIR (default $CARTTRACK_DATA)] [--baseline DIR]
       [--repeats 3] [--odometry] [--verify] [--lengths 10000,100000,250000] [--trackers pf,smoother,fixedlag,ukf]
       [--accuracy BEFORE.md AFTER.md] [--synthetic-accuracy BEFORE.md AFTER.md]
       [--lovo-run PREFIX [--code DIR]] [--lovo-compare BEFORE_PREFIX AFTER_PREFIX]
       [--out evaluation/results_tracker_speed.md]
"""
from __future__ import annotations

import argparse
import datetime
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from carttrack.benchmarking import DATA_ENV, machine, speed_sequence
from carttrack.cache import atomic_write_text, default_cache_dir

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent  # the checkout under test (its trackers run in child processes, see SPEED_CHILD)

TRACKERS = ("pf", "smoother", "fixedlag", "ukf")

# run in a subprocess whose sys.path starts at the checkout under test
SPEED_CHILD = r"""
import pickle, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from carttrack.trackers import make_tracker
meas, ctx = pickle.load(open(sys.argv[2], "rb"))
out = {}
for name in sys.argv[3].split(","):
    tr = make_tracker(name, ctx)
    c0, w0 = time.process_time(), time.perf_counter()
    traj = tr.track(meas)
    print(name, time.perf_counter() - w0, time.process_time() - c0, flush=True)
    out[name + "/pos_m"], out[name + "/heading_rad"], out[name + "/cov"] = traj.pos_m, traj.heading_rad, traj.cov
if len(sys.argv) > 4:
    np.savez(sys.argv[4], **out)
"""


def speed_odometry(ds, cache, meas):
    """The speed sequence ``meas`` with each video's visual odometry (as the default
    ``carttrack run`` has it: :func:`carttrack.protocol.make_odometry`, estimated against
    the video's references), in the order of ``benchmark.speed_sequence`` (videos 4 then
    0); the step into each video's first frame is empty."""
    from dataclasses import replace

    import numpy as np

    from carttrack.odometry import Odometry
    from carttrack.protocol import make_odometry, reference_for
    vo = make_odometry(cache)
    parts = [vo.estimate(ds.video(v), reference_for(ds, v)) for v in (4, 0) if v in ds.videos][:2]
    if sum(len(o) for o in parts) != len(meas):
        raise RuntimeError(f"odometry of {sum(len(o) for o in parts)} frames for a speed sequence of {len(meas)}")
    cat = [np.concatenate([getattr(o, f) for o in parts]) for f in
           ("dtheta_rad", "sigma_theta_rad", "dpos_m", "sigma_xy_m", "dir_rad", "sigma_dir_rad")]
    return replace(meas, odometry=Odometry(*cat, source=parts[0].source))


def speed_verified(ds, cache, meas):
    """The speed sequence ``meas`` with its candidates verified geometrically (as the
    default ``carttrack run`` verifies them: :func:`carttrack.protocol.make_geometry`,
    each video against its own references), in the order of ``benchmark.speed_sequence``
    (videos 4 then 0): the candidates then carry their verification evidence, so the
    trackers take their per-candidate covariance path (the default's), not the isotropic one."""
    from dataclasses import replace

    import numpy as np

    from carttrack.localizers.registry import make_localizer
    from carttrack.measurement import GeometricEvidence
    from carttrack.protocol import make_geometry, reference_for
    geo = make_geometry(cache)
    parts = []
    for v in [v for v in (4, 0) if v in ds.videos][:2]:
        refs = reference_for(ds, v)
        m = make_localizer("cnn", cache, k=10).fit(refs).localize(ds.video(v))
        parts.append(geo.verify(m, ds.video(v), refs))
    if sum(len(m) for m in parts) != len(meas):
        raise RuntimeError(f"verified {sum(len(m) for m in parts)} frames for a speed sequence of {len(meas)}")
    ev = GeometricEvidence(*[np.concatenate([getattr(m.evidence, f) for m in parts])
                             for f in ("inliers", "verified", "refined", "refined_cov")])
    cat = {f: np.concatenate([getattr(m, f) for m in parts]) for f in ("pos_m", "heading_rad", "score", "valid")}
    return replace(meas, **cat, cov=None if parts[0].cov is None else np.concatenate([m.cov for m in parts]),
                   ref_index=None, evidence=ev, source=parts[0].source)


def output_rows(files: dict[str, Path], trackers) -> str:
    """Per tracker, how far the second checkout's output is from the first's on the speed
    sequence (the same measurements and seed): max |position| (m), |heading| (rad, wrapped),
    |covariance| differences, and whether the three arrays are the same bit for bit."""
    import numpy as np
    (ta, fa), (tb, fb) = files.items()
    a, b = np.load(fa), np.load(fb)
    rows = [f"| tracker | max position difference (m) | max heading difference (rad) | max covariance difference "
            f"| bit-identical ({tb} vs {ta}) |", "|---|---|---|---|---|"]
    for name in trackers:
        pa, pb = a[name + "/pos_m"], b[name + "/pos_m"]
        ha, hb = a[name + "/heading_rad"], b[name + "/heading_rad"]
        ca, cb = a[name + "/cov"], b[name + "/cov"]
        dh = np.abs((ha - hb + np.pi) % (2 * np.pi) - np.pi)
        same = all(np.array_equal(x, y) for x, y in ((pa, pb), (ha, hb), (ca, cb)))
        rows.append(f"| {name} | {np.abs(pa - pb).max():.1e} | {dh.max():.1e} | {np.abs(ca - cb).max():.1e} | "
                    f"{'yes' if same else 'no'} |")
    return "\n".join(rows) + "\n"


def speed_rows(roots: dict[str, Path], seq_file: Path, n: int, trackers, repeats: int,
               outputs: dict[str, Path] | None = None) -> str:
    """The frames/s table; with ``outputs`` (tag -> .npz path) each checkout's first run
    also saves its trajectories there (for :func:`output_rows`)."""
    wall: dict = {}
    cpu: dict = {}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ""}
    for rep in range(repeats):
        for tag, root in roots.items():  # alternate the checkouts: both see the same machine load
            save = [str(outputs[tag])] if outputs and rep == 0 else []
            out = subprocess.run([sys.executable, "-c", SPEED_CHILD, str(root), str(seq_file), ",".join(trackers),
                                  *save], capture_output=True, text=True, env=env, cwd=str(root))
            if out.returncode != 0:
                raise RuntimeError(f"{tag} speed run failed: {out.stderr[-2000:]}")
            for line in out.stdout.splitlines():
                name, w, c = line.split()
                wall.setdefault((tag, name), []).append(float(w))
                cpu.setdefault((tag, name), []).append(float(c))
    tags = list(roots)
    head = "| tracker | " + " | ".join(f"{t}: frames/s (wall) | {t}: frames/s (CPU)" for t in tags)
    if len(tags) == 2:
        head += f" | speed-up ({tags[1]} / {tags[0]}, wall) | speed-up (CPU)"
    rows = [head + " |", "|" + "---|" * (1 + 2 * len(tags) + 2 * (len(tags) == 2))]
    for name in trackers:
        cells = []
        for t in tags:
            cells += [f"{n / statistics.median(wall[t, name]):.0f}", f"{n / statistics.median(cpu[t, name]):.0f}"]
        if len(tags) == 2:
            cells.append(f"{statistics.median(wall[tags[0], name]) / statistics.median(wall[tags[1], name]):.2f}x")
            cells.append(f"{statistics.median(cpu[tags[0], name]) / statistics.median(cpu[tags[1], name]):.2f}x")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


PROFILE_CHILD = r"""
import cProfile, pickle, pstats, sys
sys.path.insert(0, sys.argv[1])
from carttrack.trackers import make_tracker
meas, ctx = pickle.load(open(sys.argv[2], "rb"))
groups = {"resampling (SystematicResampler)": ("resampler.py", "__call__"),
          "gtsam optimizer (dogleg or LM)": ("~", "<built-in method gtsam.gtsam.optimize>"), "motion (pf_predict)": ("motion.py", "pf_predict"),
          "likelihood (FrameTerms.loglik)": ("measurement_models.py", "loglik"),
          "map prior": ("map_prior.py", "log_prob"), "PF output statistics": ("pf.py", "flush"),
          "Viterbi start": ("sequence.py", "candidate_sequence"), "EM factors": ("smoother.py", "em_unaries"),
          "marginals": ("smoother.py", "covariances")}
for name in sys.argv[3].split(","):
    tr = make_tracker(name, ctx)
    pr = cProfile.Profile()
    pr.enable()
    tr.track(meas)
    pr.disable()
    st = pstats.Stats(pr).stats
    total = max(v[3] for v in st.values())
    for g, (f, fn) in groups.items():
        t = sum(v[3] for k, v in st.items() if k[0].endswith(f) and k[2] == fn)
        if t > 0:
            print(name, g.replace(" ", "+"), t, total, flush=True)
"""


def profile_rows(root: Path, seq_file: Path, trackers) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ""}
    out = subprocess.run([sys.executable, "-c", PROFILE_CHILD, str(root), str(seq_file), ",".join(trackers)],
                         capture_output=True, text=True, env=env, cwd=str(root))
    if out.returncode != 0:
        raise RuntimeError(f"profile run failed: {out.stderr[-2000:]}")
    rows = ["| tracker | part | share of the tracker's time (cProfile, cumulative) |", "|---|---|---|"]
    for line in out.stdout.splitlines():
        name, part, t, total = line.split()
        rows.append(f"| {name} | {part.replace('+', ' ')} | {100 * float(t) / float(total):.0f} % |")
    return "\n".join(rows) + "\n"


def line_csv(path: Path, n: int) -> None:
    """Issue 12's repro: a cart at 0.9 m/s along x, one candidate per frame, 3 fps."""
    with open(path, "w") as f:
        f.write("t,x,y,theta\n")
        f.writelines(f"{i / 3:.4f},{0.3 * i:.3f},0,0\n" for i in range(n))


def long_rows(root: Path, lengths, trackers, timeout_s: float) -> str:
    rows = ["| frames | tracker | exit | wall s | frames/s | peak memory MiB |", "|---|---|---|---|---|---|"]
    # the CLI of the checkout at ``root`` (not whatever carttrack is installed)
    cli = f"import sys; sys.path.insert(0, {str(root)!r}); from carttrack.cli import main; sys.exit(main(sys.argv[1:]))"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ""}
    with tempfile.TemporaryDirectory() as tmp:
        for n in lengths:
            src = Path(tmp) / f"line_{n}.csv"
            line_csv(src, n)
            for name in trackers:
                out_csv = Path(tmp) / f"out_{name}_{n}.csv"
                cmd = ["/usr/bin/time", "-f", "TIME %e %M", sys.executable, "-c", cli, "smooth", str(src), "--tracker", name,
                       "--out", str(out_csv), "--no-progress"]
                try:
                    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(root), timeout=timeout_s)
                    stats = [ln for ln in r.stderr.splitlines() if ln.startswith("TIME ")]
                    rc = r.returncode
                    wall, rss = (float(stats[-1].split()[1]), int(stats[-1].split()[2]) / 1024) if stats else (None, None)
                    ok = rc == 0 and out_csv.is_file() and sum(1 for _ in open(out_csv)) == n + 1
                except subprocess.TimeoutExpired:
                    rc, wall, rss, ok = "timeout", timeout_s, None, False
                status = f"{rc}" + ("" if ok else " (no complete output)")
                rows.append(f"| {n:,} | {name} | {status} | {'-' if wall is None else f'{wall:.1f}'} | "
                            f"{'-' if not wall else f'{n / wall:.0f}'} | {'-' if rss is None else f'{rss:.0f}'} |")
                print(rows[-1], flush=True)
                out_csv.unlink(missing_ok=True)
            src.unlink()
    return "\n".join(rows) + "\n"


def error_table(md: str) -> dict:
    """(video, method) -> the row's cells, from the error table of a benchmark results
    file (``results.md``) or of its ``benchmark_artifacts/evaluate.md``."""
    out = {}
    lines = md.splitlines()  # the first table with a "| video | method |" header
    header = None
    for ln in lines:
        if ln.startswith("| video |"):
            header = [c.strip() for c in ln.strip("|").split("|")]
        elif header and ln.startswith("|") and not ln.startswith("|---"):
            cells = [c.strip() for c in ln.strip("|").split("|")]
            out[cells[0], cells[1]] = dict(zip(header, cells))
        elif header and not ln.startswith("|"):
            break
    return out


def accuracy_rows(before: Path, after: Path) -> str:
    a, b = error_table(before.read_text()), error_table(after.read_text())
    keys = ("mean pos (m)", "median pos (m)", "p95 pos (m)", "max pos (m)", "mean ori (deg)", "median ori (deg)")
    rows = ["| video | method | " + " | ".join(f"{k} before / after" for k in keys) + " | same |",
            "|---|---|" + "---|" * (len(keys) + 1)]
    for key in a:
        if key not in b:
            continue
        same = all(a[key][k] == b[key][k] for k in keys)
        rows.append(f"| {key[0]} | {key[1]} | " + " | ".join(f"{a[key][k]} / {b[key][k]}" for k in keys)
                    + f" | {'yes' if same else 'NO'} |")
    return "\n".join(rows) + "\n"


# leave-one-video-out accuracy of one checkout, in a subprocess whose sys.path starts at it:
# argv ROOT DATA|--synthetic OUT.json; real data with verification off and on (verify="both"),
# odometry on (the default); the exact pooled and per-video means
LOVO_CHILD = r"""
import datetime, json, os, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import carttrack
assert str(Path(carttrack.__file__).resolve()).startswith(str(Path(sys.argv[1]).resolve())), carttrack.__file__
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.protocol import evaluate_lovo
cache = default_cache_dir()
syn = sys.argv[2] == "--synthetic"
if syn:
    from carttrack.synthetic import SyntheticConfig, ensure_synthetic_store
    data = ensure_synthetic_store(cache, SyntheticConfig(seed=0), progress=False)
else:
    data = Path(sys.argv[2])
ds = load_dataset(data)
t0, l0 = time.perf_counter(), os.getloadavg()
ev = evaluate_lovo(ds, ["cnn"], sys.argv[4].split(","), 10, cache, 0, progress=False, **({} if syn else {"verify": "both"}))
out = {"root": sys.argv[1], "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
       "wall_s": time.perf_counter() - t0, "load_start": l0, "load_end": os.getloadavg(), "methods": {}}
for m in ev.methods:
    out["methods"][m] = {("all" if v is None else str(v)): [ev.stats(m, v).pos_mean_m, ev.stats(m, v).ori_mean_deg]
                         for v in [*ev.videos, None]}
atomic_write_text(Path(sys.argv[3]), json.dumps(out, indent=1))
"""

# the accuracy rule of a result-changing speed-up (issue 17 item 3): per changed tracker, pooled
# mean position error up by at most this (m), pooled mean orientation error by at most this (deg),
# and no single video's mean position error up by more than this (m)
RULE_POOLED_POS_M, RULE_POOLED_ORI_DEG, RULE_VIDEO_POS_M = 0.002, 0.05, 0.01


def lovo_run(root: Path, data: Path | None, out: Path, trackers) -> None:
    """Leave-one-video-out means of checkout ``root`` into ``out`` (JSON): on the real
    data ``data`` (verification off and on) or, with ``data`` None, the synthetic store."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ""}
    r = subprocess.run([sys.executable, "-c", LOVO_CHILD, str(root), "--synthetic" if data is None else str(data),
                        str(out), ",".join(["none", *trackers])], capture_output=True, text=True, env=env,
                       cwd=str(root))
    if r.returncode != 0:
        raise RuntimeError(f"leave-one-video-out run of {root} failed: {r.stderr[-2000:]}")


def lovo_rows(before: dict, after: dict) -> tuple[str, bool]:
    """Per method and video the mean position / orientation error before and after (4 and 3
    decimals), and per changed method the rule's verdict; True when every changed method
    passes it."""
    rows = ["| method | video | mean pos (m) before / after | change (m) | mean ori (deg) before / after | change (deg) "
            "| rule |", "|---|---|---|---|---|---|---|"]
    ok_all = True
    for m, per in before["methods"].items():
        if m not in after["methods"]:
            continue
        new = after["methods"][m]
        same = per == new
        vids = [v for v in per if v != "all"]
        worst = max(new[v][0] - per[v][0] for v in vids)
        dp, do = new["all"][0] - per["all"][0], new["all"][1] - per["all"][1]
        ok = same or (dp <= RULE_POOLED_POS_M and do <= RULE_POOLED_ORI_DEG and worst <= RULE_VIDEO_POS_M)
        ok_all &= ok
        for v in [*vids, "all"]:
            verdict = ("same" if same else ("pass" if ok else "**FAIL**")) if v == "all" else ""
            rows.append(f"| {m} | {v} | {per[v][0]:.4f} / {new[v][0]:.4f} | {new[v][0] - per[v][0]:+.4f} | "
                        f"{per[v][1]:.3f} / {new[v][1]:.3f} | {new[v][1] - per[v][1]:+.3f} | {verdict} |")
    return "\n".join(rows) + "\n", ok_all


def _commit(root: Path) -> str:
    try:
        out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"], capture_output=True, text=True)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ[DATA_ENV]) if os.environ.get(DATA_ENV) else None,
                    help=f"EgoCart-style dataset folder (default: ${DATA_ENV})")
    ap.add_argument("--baseline", type=Path, default=None, help="another carttrack checkout to compare with")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lengths", default="10000,100000,250000")
    ap.add_argument("--trackers", default=",".join(TRACKERS))
    ap.add_argument("--long-timeout", type=float, default=1800.0)
    ap.add_argument("--accuracy", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    ap.add_argument("--synthetic-accuracy", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    ap.add_argument("--lovo-run", type=Path, metavar="PREFIX",
                    help="leave-one-video-out accuracy of --code (real data, verification off and on, and the "
                    "synthetic store) into PREFIX_real.json and PREFIX_synthetic.json")
    ap.add_argument("--lovo-compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"),
                    help="two --lovo-run prefixes: every video before / after and the accuracy rule's verdict")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: speed,long")
    ap.add_argument("--odometry", action="store_true",
                    help="speed sequence with each video's visual odometry (as the default `carttrack run`)")
    ap.add_argument("--verify", action="store_true",
                    help="speed sequence with its candidates verified (as the default `carttrack run`: the "
                         "trackers' per-candidate covariance path)")
    ap.add_argument("--code", type=Path, default=ROOT, help="the checkout whose trackers the long-sequence runs and --lovo-run use")
    ap.add_argument("--out", type=Path, default=HERE / "results_tracker_speed.md")
    args = ap.parse_args(argv)
    trackers = [t for t in args.trackers.split(",") if t]
    skip = set(args.skip.split(","))
    started = datetime.datetime.now(datetime.timezone.utc)
    load0 = os.getloadavg()
    md = (f"# Tracker speed, long sequences and accuracy\n\n"
          f"- command: `python evaluation/tracker_speed.py {' '.join(argv if argv is not None else sys.argv[1:])}`\n"
          f"- machine: {machine()}; **shared with other jobs** (load average at the start "
          f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} on {os.cpu_count()} CPUs): compare numbers within a table, "
          f"not with other files\n- date: {started.isoformat(timespec='seconds')}\n- code: {_commit(ROOT)}\n"
          f"- trackers single-threaded (OMP_NUM_THREADS=1), each run in its own process\n\n")
    if "speed" not in skip:
        from carttrack.data import load_dataset
        from carttrack.protocol import store_context
        if args.data is None:
            ap.error(f"no dataset: give --data DIR or set {DATA_ENV}")
        ds = load_dataset(args.data)
        cache = default_cache_dir()
        meas = speed_sequence(ds, cache, 10)
        if args.verify:
            meas = speed_verified(ds, cache, meas)
        if args.odometry:
            meas = speed_odometry(ds, cache, meas)
        geo = None
        if args.verify:  # calibration pairs verified too (and with their odometry), as run's
            from carttrack.protocol import make_geometry, make_odometry
            geo = {"geometry": make_geometry(cache), "odometry": make_odometry(cache) if args.odometry else None}
        ctx = store_context("cnn", [ds.video(v) for v in ds.labelled_ids], cache, 10, 0, **(geo or {}))
        with tempfile.TemporaryDirectory() as tmp:
            seq_file = Path(tmp) / "seq.pkl"
            seq_file.write_bytes(pickle.dumps((meas, ctx)))
            roots = {"before": args.baseline.resolve(), "after": ROOT} if args.baseline else {"this": ROOT}
            t0 = time.perf_counter()
            outputs = {tag: Path(tmp) / f"out_{tag}.npz" for tag in roots}
            table = speed_rows(roots, seq_file, len(meas), trackers, args.repeats, outputs)
            same = output_rows(outputs, trackers) if len(roots) == 2 else ""
            prof = profile_rows(ROOT, seq_file, [t for t in ("pf", "smoother") if t in trackers])
        md += (f"## Speed on the {len(meas):,}-frame speed sequence (videos 4 then 0"
               f"{', verified' if args.verify else ''}{', with their visual odometry' if args.odometry else ''}), "
               "measurements precomputed\n\n"
               + (f"before: `{args.baseline}`; after: this checkout. " if args.baseline else "")
               + f"Median of {args.repeats} runs per checkout, the checkouts alternating "
               f"({time.perf_counter() - t0:.0f} s in all).\n\n" + table + "\n"
               + ("The outputs on this sequence (each checkout's first run, same measurements and seed):\n\n"
                  + same + "\n" if same else "")
               + "Where the time goes now (this checkout, one profiled run; parts overlap where one calls "
               "another, e.g. the smoother's PF start):\n\n" + prof + "\n")
        print(table, flush=True)
    if "long" not in skip:
        lengths = [int(x) for x in args.lengths.split(",") if x]
        md += ("## Long sequences: `carttrack smooth` on issue 12's straight-line input (one candidate per frame, "
               "3 fps), per tracker\n\nwall time and peak resident memory of the whole command (reading, "
               "tracking, writing) from `/usr/bin/time`; exit 0 with every row written is success.\n\n"
               + f"code: `{args.code}` ({_commit(args.code) if (args.code / '.git').exists() else 'a snapshot'})\n\n"
               + long_rows(args.code.resolve(), lengths, trackers, args.long_timeout) + "\n")
    if args.lovo_run:
        if args.data is None:
            ap.error(f"--lovo-run needs the real data: give --data DIR or set {DATA_ENV}")
        for kind, data in (("real", args.data), ("synthetic", None)):
            t0 = time.perf_counter()
            lovo_run(args.code.resolve(), data, Path(f"{args.lovo_run}_{kind}.json"), trackers)
            print(f"leave-one-video-out ({kind}) of {args.code}: {time.perf_counter() - t0:.0f} s", flush=True)
    if args.lovo_compare:
        import json
        for kind in ("real", "synthetic"):
            b, a = (json.loads(Path(f"{p}_{kind}.json").read_text()) for p in args.lovo_compare)
            table, ok = lovo_rows(b, a)
            md += (f"## Leave-one-video-out accuracy ({kind}{': verification off (cnn) and on (cnn+verify)' if kind == 'real' else ''}"
                   f"), before (`{b['root']}`, {b['date']}, load {b['load_start'][0]:.1f}) / after (`{a['root']}`, "
                   f"{a['date']}, load {a['load_start'][0]:.1f})\n\nRule per changed method: pooled mean position error "
                   f"up by at most {RULE_POOLED_POS_M} m, pooled mean orientation error by at most {RULE_POOLED_ORI_DEG} "
                   f"deg, no video's mean position error up by more than {RULE_VIDEO_POS_M} m. "
                   f"**{'Every changed method passes.' if ok else 'A changed method FAILS the rule.'}**\n\n" + table + "\n")
    if args.accuracy:
        md += (f"## Accuracy on the real videos, leave-one-video-out, cnn localizer: before (`{args.accuracy[0]}`) "
               f"/ after (`{args.accuracy[1]}`)\n\n" + accuracy_rows(*args.accuracy) + "\n")
    if args.synthetic_accuracy:
        md += (f"## Accuracy on the synthetic store: before (`{args.synthetic_accuracy[0]}`) / after "
               f"(`{args.synthetic_accuracy[1]}`)\n\n" + accuracy_rows(*args.synthetic_accuracy) + "\n")
    load1 = os.getloadavg()
    md += f"Load average at the end: {load1[0]:.1f} / {load1[1]:.1f} / {load1[2]:.1f}.\n"
    atomic_write_text(args.out, md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
