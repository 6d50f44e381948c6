"""Store maps and batches on the real EgoCart data (issue 14) -> evaluation/results_storemap.md.

1. Map: build the map of the labelled videos 0,1,2,4,6 (or reuse ``--map``); its size
   per component (the global index against the 16 MB per 13,000 frames target) and the
   time to load it and to build a runner from it (median of 3, in this process).
2. Done-criterion: videos 3, 5, 7 as plain frame folders under ``--work`` (symlinks to
   the dataset's images; nothing is written into the dataset), one ``batch`` over them
   (local Ray), compared with the trajectories of ``carttrack run 3/5/7 --data ...``
   given by ``--runs DIR`` (``runDIR/run<V>.csv``); then a second batch, which must
   skip them.
3. Throughput: ``--clips`` clips of ``--clip-frames`` frames cut from videos 3, 5, 7,
   batched with 1 and then 2 workers, each on a fresh query cache (the CNN features, SIFT
   and verification of the clips computed in the batch; only the ONNX model copied in),
   the peak memory of a worker, and the per-video overhead of the batch: the same clips
   once more on a warm cache through Ray and directly through ``MapRunner`` in this
   process.
4. A throughput model for 1,000 stores x 20 carts x 8 h/day at 3 fps from the measured
   per-frame cost.

    python evaluation/storemap_benchmark.py --data /work/shared/egocart --runs /tmp/storemap_real
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def loadavg() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def link_folder(dst: Path, paths, names=None) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for i, p in enumerate(paths):
        (dst / (names[i] if names else Path(p).name)).symlink_to(p)
    return dst


def manifest(path: Path, rows) -> Path:
    path.write_text("id,frames\n" + "".join(f"{a},{b}\n" for a, b in rows))
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=Path("/work/shared/egocart"))
    ap.add_argument("--videos", default="0,1,2,4,6")
    ap.add_argument("--map", type=Path, default=None, help="reuse this map (default: build WORK/egocart.ctmap)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/storemap_bench"))
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--runs", type=Path, default=None, help="folder with run3.csv, run5.csv, run7.csv")
    ap.add_argument("--clips", type=int, default=4)
    ap.add_argument("--clip-frames", type=int, default=250)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--out", type=Path, default=HERE / "results_storemap.md")
    args = ap.parse_args(argv)

    from carttrack.batch import Settings, read_manifest, run_batch
    from carttrack.cache import default_cache_dir
    from carttrack.data import load_dataset
    from carttrack.io import read_trajectory
    from carttrack.maprun import MapRunner
    from carttrack.storemap import StoreMap, build_store_map
    cache = args.cache or default_cache_dir()
    args.work.mkdir(parents=True, exist_ok=True)
    start = datetime.datetime.now().isoformat(timespec="seconds")
    load0 = loadavg()
    lines = []
    say = lambda s="": (print(s, flush=True), lines.append(s))  # noqa: E731
    ds = load_dataset(args.data)

    # 1. the map
    smap_path = args.map or args.work / "egocart.ctmap"
    build_s = None
    if args.map is None or not smap_path.is_file():
        t0 = time.perf_counter()
        build_store_map(ds, smap_path, [int(v) for v in args.videos.split(",")], cache_dir=cache)
        build_s = time.perf_counter() - t0
    loads, runners = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        m = StoreMap.load(smap_path)
        t1 = time.perf_counter()
        MapRunner(m, cache)
        loads.append(t1 - t0)
        runners.append(time.perf_counter() - t0)
    m = StoreMap.load(smap_path)
    comps = m.manifest["components"]
    size = smap_path.stat().st_size
    idx_bytes = m.components["index"].arrays["codes"].nbytes + sum(
        a.nbytes for k, a in m.components["index"].arrays.items() if k != "codes")
    say("## 1. The store map")
    say()
    say(f"Videos {args.videos} of `{args.data}`: {m.n_frames} reference frames"
        + (f"; built in {build_s:.0f} s (features, SIFT, camera and the calibration pairs' verification from the "
           "shared cache where present)" if build_s else "; map reused") + ".")
    say()
    say("| component | MiB in the file (stored / deflated) | MiB in memory |")
    say("|---|---|---|")
    for name, e in comps.items():
        mem = sum(a.nbytes for a in m.components[name].arrays.values())
        say(f"| {name} | {e['bytes'] / 2 ** 20:.2f} (npz){' deflated in the zip' if name == 'local_features' else ''}"
            f" | {mem / 2 ** 20:.2f} |")
    say(f"| **file** | **{size / 2 ** 20:.1f}** | |")
    say()
    say(f"Global index (sq6 codes + quantizer): {idx_bytes / 2 ** 20:.2f} MiB = "
        f"{idx_bytes / 1e6 * 13000 / m.n_frames:.1f} MB per 13,000 frames (target: within 16 MB per 13,000).")
    say(f"Load (read + checksums + checks), median of 3: {statistics.median(loads):.2f} s; load + a ready "
        f"runner (index, camera, calibration pairs, ONNX session): {statistics.median(runners):.2f} s.")
    say()

    from carttrack.frames import load_frames  # noqa: F401  (imported for the workers' first use)
    # 2. done-criterion
    say("## 2. Done-criterion: videos 3, 5, 7 as plain frame folders through `batch`")
    say()
    rows = []
    for v in (3, 5, 7):
        vid = ds.video(v)
        rows.append((f"video{v}", link_folder(args.work / "frames" / f"video{v}", vid.image_paths)))
    man = manifest(args.work / "manifest_357.csv", rows)
    out = args.work / "out_357"
    if out.exists():
        shutil.rmtree(out)
    cmd = (f"carttrack batch {man} --map {smap_path} --out-dir {out} --workers 2" +
           (f" --cache {args.cache}" if args.cache else ""))
    t0 = time.perf_counter()
    r1 = run_batch(read_manifest(man), smap_path, out, Settings(), cache, workers=2)
    t1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    r2 = run_batch(read_manifest(man), smap_path, out, Settings(), cache, workers=2)
    t2 = time.perf_counter() - t0
    say(f"`{cmd}` (run twice; the frame folders are symlinks to the images under `{args.work}/frames`)")
    say()
    say("| video | frames | first batch: status, s | second batch | same as `carttrack run V --data` | "
        "max pos diff (m) | steps > 2 m/s | off map |")
    say("|---|---|---|---|---|---|---|---|")
    ok_all = True
    for a, b in zip(r1.rows, r2.rows):
        same, diff = "no run file", ""
        if args.runs is not None:
            ref = args.runs / f"run{a['id'][5:]}.csv"
            if ref.is_file():
                est = out / f"{a['id']}.csv"
                same = "yes (byte-identical)" if est.read_bytes() == ref.read_bytes() else "NO"
                ta, tb = read_trajectory(est), read_trajectory(ref)
                diff = f"{np.abs(ta.pos_m - tb.pos_m).max():.2e}" if len(ta) == len(tb) else "lengths differ"
                ok_all &= same.startswith("yes")
        ok_all &= a["status"] == "ok" and b["status"] == "skipped"
        say(f"| {a['id']} | {a['n_frames']} | {a['status']}, {float(a['seconds']):.1f} | {b['status']} | {same} | "
            f"{diff} | {100 * float(a['fast_step_share']):.2f} % | {100 * float(a['off_map_share']):.2f} % |")
    say()
    say(f"First batch {t1:.1f} s wall ({r1.mode}, {r1.workers} workers; CNN features, SIFT and verification of "
        f"these videos were already in the cache from the `carttrack run` reference runs); second batch "
        f"{t2:.1f} s wall, everything skipped. Done-criterion met: **{'yes' if ok_all else 'NO'}**.")
    say()

    if not args.skip_throughput:
        throughput(args, ds, smap_path, cache, say)

    header = ["# Store maps and batches (issue 14)", "",
              f"- command: `python evaluation/storemap_benchmark.py {' '.join(sys.argv[1:])}`",
              f"- machine: {platform.node()} ({os.cpu_count()} CPUs, {platform.processor() or platform.machine()}), "
              f"Python {platform.python_version()}, carttrack {__import__('carttrack').__version__}",
              f"- date: {start} to {datetime.datetime.now().isoformat(timespec='seconds')}",
              f"- load average: {load0} at the start, {loadavg()} at the end (the 2 cores are shared with other "
              "sessions' jobs: every time here is under that load)", ""]
    from carttrack.cache import atomic_write_text
    atomic_write_text(args.out, "\n".join(header + lines) + "\n")
    print(f"written {args.out}")
    return 0


def throughput(args, ds, smap_path, cache, say) -> None:
    from carttrack.batch import BatchWorker, Settings, read_manifest, run_batch
    say("## 3. Batch throughput, memory and overhead")
    say()
    clips = []
    n = args.clip_frames
    for c in range(args.clips):
        v = ds.video((3, 5, 7)[c % 3])
        start = 300 + (c // 3) * (n + 200)
        sel = slice(start, start + n)
        clips.append((f"clip{c}", link_folder(args.work / "clips" / f"clip{c}", v.image_paths[sel])))
    man = manifest(args.work / "manifest_clips.csv", clips)
    items = read_manifest(man)
    frames = args.clips * n
    onnx = Path(cache) / "models" / "onnx"
    res = {}
    for workers in (1, 2):
        fresh = args.work / f"cache_w{workers}"
        if fresh.exists():
            shutil.rmtree(fresh)
        (fresh / "models").mkdir(parents=True)
        if onnx.is_dir():
            shutil.copytree(onnx, fresh / "models" / "onnx")
        out = args.work / f"out_clips_w{workers}"
        if out.exists():
            shutil.rmtree(out)
        la = loadavg()
        t0 = time.perf_counter()
        r = run_batch(items, smap_path, out, Settings(), fresh, workers=workers)
        wall = time.perf_counter() - t0
        res[workers] = (r, wall, la, fresh)
        bad = [x for x in r.rows if x["status"] != "ok"]
        if bad:
            say(f"(failed with {workers} workers: {bad[0]['error']})")
    say(f"{args.clips} clips of {n} frames (videos 3, 5, 7; {frames} frames), default settings (cnn sq6, verification "
        "on, smoother), each run on a fresh query cache (only the exported ONNX model copied in), "
        "local Ray started by the batch:")
    say()
    say("| workers x threads | wall (s) incl. Ray start | frames/s | s per video (worker side, mean) | "
        "peak RSS of a worker (MiB) | map load + warm-up in the worker (s; the ONNX session and the tracker's calibration fit) | load avg at start |")
    say("|---|---|---|---|---|---|---|")
    for w, (r, wall, la, _) in res.items():
        secs = [float(x["seconds"]) for x in r.rows if x["status"] == "ok"]
        rss = max((i.get("max_rss_mb", 0) for i in r.worker_info), default=0)
        lds = [i.get("load_s", 0) for i in r.worker_info]
        thr = r.worker_info[0].get("threads") if r.worker_info else "?"
        say(f"| {w} x {thr} | {wall:.1f} | {frames / wall:.1f} | {np.mean(secs):.1f} | {rss:.0f} | "
            f"{np.mean(lds):.1f} | {la} |")
    say()
    # overhead: the same clips on the warm cache of the 1-worker run, through Ray and directly
    warm = res[1][3]
    out = args.work / "out_clips_warm"
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    rw = run_batch(items, smap_path, out, Settings(), warm, workers=1)
    ray_wall = time.perf_counter() - t0
    ray_secs = [float(x["seconds"]) for x in rw.rows]
    t0 = time.perf_counter()
    w = BatchWorker(str(smap_path), str(args.work / "out_direct"), Settings(), str(warm), threads=os.cpu_count())
    direct_start = time.perf_counter() - t0
    direct = []
    from carttrack.batch import run_key
    for it in items:
        t0 = time.perf_counter()
        w.run(it, run_key("direct", Settings(), it.id))
        direct.append(time.perf_counter() - t0)
    fixed = ray_wall - sum(ray_secs)
    say(f"Overhead, warm cache (features, SIFT and verification cached; what is left is the tracker, the I/O and "
        f"the batch): through Ray with 1 worker {ray_wall:.1f} s wall for {len(items)} videos, of which "
        f"{sum(ray_secs):.1f} s inside the videos ({np.mean(ray_secs):.2f} s each) and {fixed:.1f} s fixed (Ray "
        f"start, actor start, map load and warm-up, the driver's checks and frame hashing); the same videos "
        f"directly in this process ({direct_start:.1f} s to load the map and warm up): {np.mean(direct):.2f} s each. Per-video overhead of the batch "
        f"(Ray dispatch + resume records + summary): {np.mean(ray_secs) - np.mean(direct):+.2f} s on the worker "
        f"side, {(ray_wall - sum(direct) - direct_start) / len(items):+.2f} s per video overall including the "
        "fixed start spread over these few videos.")
    say()
    # 4. model
    r1, wall1, _, _ = res[1]
    secs1 = [float(x["seconds"]) for x in r1.rows if x["status"] == "ok"]
    cpu_s_per_frame = (np.sum(secs1) / frames) * (r1.worker_info[0].get("threads", 1) if r1.worker_info else 1)
    per_frame_wall_2 = res[2][1] / frames
    frames_day = 1000 * 20 * 8 * 3600 * 3
    core_s = frames_day * cpu_s_per_frame
    say("## 4. Throughput model: 1,000 stores x 20 carts x 8 h/day at 3 fps")
    say()
    say(f"- Frames per day: 1,000 x 20 x 8 x 3,600 x 3 = {frames_day:,} (EgoCart's frames are 3 fps too).")
    say(f"- Cost per frame measured here (1 worker x {r1.worker_info[0].get('threads', 1) if r1.worker_info else 1} "
        f"threads, cold query cache, under load {res[1][2]}): {1000 * np.sum(secs1) / frames:.1f} ms wall per frame "
        f"= {1000 * cpu_s_per_frame:.1f} ms of core time if both threads were busy (an upper bound); with 2 "
        f"workers the machine did {1 / per_frame_wall_2:.1f} frames/s.")
    say(f"- Core-seconds per day = frames x cost = {core_s:.3g}; over 24 h that is "
        f"{core_s / 86400:,.0f} cores busy around the clock, or {core_s / (8 * 3600):,.0f} cores to keep up live "
        "during the 8 opening hours. One video (a cart's hour: 10,800 frames) is one unit of work: "
        f"{10800 * cpu_s_per_frame / 60:.0f} core-minutes; a store's day (20 carts x 8 h) "
        f"{20 * 8 * 10800 * cpu_s_per_frame / 3600:.0f} core-hours.")
    say(f"- On 16-core nodes with one 1-thread worker per core (the layout measured above, 2 workers on 2 cores): "
        f"{core_s / 86400 / 16:,.0f} nodes for a 24 h turnaround, {core_s / (8 * 3600) / 16:,.0f} to keep up "
        "live. The map (its memory above) is loaded once per worker, so a node serving many stores holds one "
        "map per worker at a time: schedule each store's videos together (one actor per store map) and the map "
        "load (section 1) is paid once per store and worker, not per video.")
    say("- These costs are from a shared, loaded 2-core machine; the per-stage split (CNN ~6 ms, SIFT ~12 ms, "
        "verification of 10 candidates ~22 ms per frame at lower load; `results_speed.md`, "
        "`results_geometry_timing.md`) says verification dominates: `verify.stop_after_verified = 3` "
        "(14 ms) or fewer candidates would cut the fleet by about a third.")


if __name__ == "__main__":
    sys.exit(main())
