"""The command line of store maps (issue 14): ``map build``, ``map info``, ``run --map``
(``--frames``), ``batch``. Like :mod:`carttrack.cli`, it only parses arguments, calls
the library and prints; :mod:`carttrack.cli` registers these parsers and commands."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from .errors import CarttrackError


def positive_int(s: str) -> int:
    """argparse type of a count option (--k, --every, --workers): an integer >= 1."""
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def add_run_options(p: argparse.ArgumentParser) -> None:
    """``run``'s options for store maps and new footage."""
    p.add_argument("--map", type=Path, default=None, metavar="STORE.ctmap",
                   help="localize against this store map (carttrack map build) instead of the dataset's other videos")
    p.add_argument("--frames", type=Path, default=None, metavar="PATH",
                   help="new footage (with --map): a folder of frames (times from EgoCart names or a times.csv "
                        "with name,t) or a video file")
    p.add_argument("--every", type=positive_int, default=None, help="keep every N-th frame of --frames (default 1)")
    add_format(p)


def add_covariance_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-calibrate-covariance", action="store_true",
                   help="keep the tracker's own per-frame covariance (by default it is calibrated: a position "
                        "and heading scale and floor fitted so that the reference videos' runs, each tracked "
                        "against the other reference videos, have nominal 68 %%/95 %% coverage)")


def add_format(p: argparse.ArgumentParser, what: str = "trajectory file") -> None:
    p.add_argument("--format", choices=("csv", "tum"), default="csv",
                   help=f"{what} format: csv (carttrack's, default) or tum (timestamp tx ty tz qx qy qz qw, for evo)")


def add_parsers(sub, common, verify_args, tracker_names, default_tracker) -> None:
    p = sub.add_parser("map", help="store maps: build one from labelled videos, or describe one")
    msub = p.add_subparsers(dest="map_command", required=True)
    b = msub.add_parser("build", help="map a store once from its labelled videos")
    b.add_argument("--out", type=Path, required=True, metavar="STORE.ctmap", help="the store map file to write")
    b.add_argument("--videos", default=None, help="comma-separated labelled reference videos (default: every "
                   "labelled video of the dataset)")
    b.add_argument("--localizer", choices=("cnn",), default="cnn", help="retrieval localizer of the map (cnn)")
    b.add_argument("--index", default=None, help="index storage (an IndexSpec name, default sq6)")
    b.add_argument("--k", type=positive_int, default=10, help="candidates per frame (default 10)")
    verify_args(b)
    common(b)
    i = msub.add_parser("info", help="check a store map and describe it")
    i.add_argument("map", type=Path, metavar="STORE.ctmap")
    i.add_argument("-v", "--verbose", action="store_true", help="log to stderr")  # reads nothing else: no --cache

    p = sub.add_parser("batch", help="localize many videos against one store map (on Ray when installed)")
    p.add_argument("manifest", type=Path, metavar="MANIFEST.csv", help="header id,frames[,truth]; one video per row")
    p.add_argument("--map", type=Path, required=True, metavar="STORE.ctmap")
    p.add_argument("--out-dir", type=Path, required=True, help="folder for <id>.csv (or .tum) and summary.csv")
    p.add_argument("--address", default=None, help="join this Ray cluster (default: start a local Ray for the batch)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="Ray actors, each holding the map (default: the CPU count)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads per worker (default: CPUs / workers locally, 1 on a cluster)")
    p.add_argument("--in-process", action="store_true", help="run the videos one after another in this process "
                   "(no Ray)")
    p.add_argument("--tracker", choices=[t for t in tracker_names], default=default_tracker)
    p.add_argument("--config", type=Path, default=None, help="tracker config TOML")
    p.add_argument("--every", type=positive_int, default=1, help="keep every N-th frame of each video (default 1)")
    add_format(p, "per-video trajectory")
    add_covariance_arg(p)
    common(p, data=False)


def _load_map(path: Path):
    from .storemap import StoreMap
    return StoreMap.load(path)


def cmd_map(args, check_outputs, dataset_of) -> int:
    if args.map_command == "info":
        import json
        m = _load_map(args.map)
        print(m.describe())
        for name, e in m.manifest["components"].items():
            print(f"  {name}: {e['bytes'] / 2 ** 20:.2f} MiB{'' if e.get('required', True) else ' (optional)'}")
        print("provenance: " + json.dumps({k: v for k, v in m.provenance.items() if k != "verify_config"},
                                           sort_keys=True))
        return 0
    import time

    from .cache import default_cache_dir
    from .storemap import build_store_map
    cache = args.cache or default_cache_dir()
    check_outputs([("store map", args.out)], [("cache folder", cache)])
    videos = None
    if args.videos:
        try:
            videos = [int(v) for v in args.videos.split(",") if v.strip()]
        except ValueError:
            raise CarttrackError(f"--videos must be comma-separated numbers, got {args.videos!r}") from None
    ds, origin, _ = dataset_of(args)
    print(f"data: {origin}")
    t0 = time.perf_counter()
    build_store_map(ds, args.out, videos, args.localizer, args.k, cache, args.seed, verify=not args.no_verify,
                    verify_config=args.verify_config, progress=not args.no_progress, index=args.index,
                    odometry_config=args.odometry_config, odometry=not args.no_odometry)
    m = _load_map(args.out)
    print(m.describe())
    print(f"store map written to {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_run_map(args, check_outputs, check_tracker_options, dataset_of, plot=None) -> int:
    """``run`` with ``--map`` (and ``--frames`` or a dataset VIDEO)."""
    from .cache import default_cache_dir
    from .methods import Method, calibration_note
    from .io import write_trajectory_as
    from .maprun import MapRunner, plausibility
    if args.every is not None and args.frames is None:
        raise CarttrackError("--every applies to --frames only")
    if args.map is None:
        raise CarttrackError("--frames needs --map STORE.ctmap (the store to localize against)")
    if (args.video is None) == (args.frames is None):
        raise CarttrackError("with --map give either VIDEO (of --data) or --frames PATH, not both" if args.video
                             is not None else "with --map give --frames PATH (or a VIDEO of --data)")
    if args.localizer != "cnn":
        raise CarttrackError(f"--localizer {args.localizer}: a store map holds the cnn retrieval index")
    stem = f"trajectory_{args.video}" if args.video is not None else f"trajectory_{args.frames.stem or 'frames'}"
    out = args.out or Path(stem + (".tum" if args.format == "tum" else ".csv"))
    cache = args.cache or default_cache_dir()
    check_outputs([("trajectory", out), ("plot", args.plot)], [("cache folder", cache)])
    check_tracker_options(args.tracker, args.config, args.k, "cnn")
    smap = _load_map(args.map)
    print(smap.describe())
    if getattr(args, "odometry_config", None) is not None:
        raise CarttrackError(f"--odometry-config {args.odometry_config}: the store map {args.map} fixes the visual "
                             "odometry's config and calibration; rebuild the map with `map build --odometry-config`")
    runner = MapRunner(smap, cache, args.seed, progress=not args.no_progress, verify=False if args.no_verify else None,
                       verify_config=args.verify_config, k=args.k, odometry=not args.no_odometry,
                       calibrate_covariance=not args.no_calibrate_covariance)
    truth = None
    if args.frames is not None:
        from .frames import load_frames
        video = load_frames(args.frames, args.every or 1, cache, progress=not args.no_progress)
        print(f"frames: {video.origin}: {len(video)} frames")
        label = str(args.frames)
    else:
        ds, origin, _ = dataset_of(args)
        print(f"data: {origin}")
        video = ds.video(args.video)
        refs = {n for v in smap.reference for n in v.names}
        if any(n in refs for n in video.names):
            raise CarttrackError(f"video {args.video} is one of the store map's reference videos: localizing it "
                                 "against itself says nothing")
        truth = video if video.labelled else None
        label = f"video {args.video}"
    res = runner.run(video, args.tracker, args.config)
    write_trajectory_as(out, res.trajectory, args.format)
    ev = res.measurements.evidence
    verified = ("off" if ev is None else f"on ({100 * ev.verified.any(axis=1).mean():.1f}% of frames with a verified "
                f"candidate, {100 * ev.refined.mean():.1f}% refined from bearings)")
    print(f"{label}: {len(res.trajectory)} frames, localizer=cnn tracker={args.tracker}, verification {verified}, "
          f"reference videos {','.join(str(v.video_id) for v in res.reference)} (from the map)")
    if Method.from_option("cnn", args.tracker).tracks:
        from .uncertainty import calibration_line
        print("calibration: " + calibration_note("cnn"))
        print(calibration_line(res.cov_calibration if runner.calibrate_covariance else None))
    figs = plausibility(res.trajectory, smap.ref_pos_m)
    print(f"plausibility: {100 * figs['fast_step_share']:.2f}% of steps faster than 2 m/s, "
          f"{100 * figs['off_map_share']:.2f}% of frames off the map")
    if truth is not None:
        from .metrics import error_stats
        print("errors: " + error_stats(res.trajectory, truth).summary())
        if res.trajectory.cov is not None:
            from .uncertainty import CoverageStats
            print("uncertainty: " + CoverageStats.of(res.trajectory, truth.pos_m, truth.heading_rad).summary())
    else:
        print("errors: no ground truth")
    print(f"trajectory written to {out}")
    if args.plot and plot is not None:
        plot(args.plot, res, None if truth is None else truth.pos_m, f"{label}: cnn + {args.tracker} (store map)")
        print(f"plot written to {args.plot}")
    return 0


def cmd_batch(args, check_outputs, check_tracker_options) -> int:
    from .batch import Settings, read_manifest, run_batch
    from .cache import default_cache_dir
    cache = args.cache or default_cache_dir()
    check_outputs(folders=[("output folder", args.out_dir), ("cache folder", cache)])
    check_tracker_options(args.tracker, args.config, None, "cnn")
    if args.in_process and (args.address or args.workers):
        raise CarttrackError("--in-process runs without Ray: --address and --workers do not apply")
    items = read_manifest(args.manifest)
    settings = Settings(args.tracker, args.config, args.format, args.every, args.seed,
                        calibrate_covariance=not args.no_calibrate_covariance)
    res = run_batch(items, args.map, args.out_dir, settings, cache, args.workers, args.address, args.in_process,
                    progress=not args.no_progress, threads=args.threads)
    counts = {s: sum(r["status"] == s for r in res.rows) for s in ("ok", "skipped", "failed")}
    print(f"batch ({res.mode}, {res.workers} worker(s)): {counts['ok']} run, {counts['skipped']} skipped (done "
          f"before with the same map, settings and frames), {counts['failed']} failed, in {res.wall_s:.1f} s")
    for r in res.rows:
        if r["status"] == "failed":
            print(f"  {r['id']}: {r['error']}")
    print(f"summary written to {args.out_dir / 'summary.csv'}")
    return 1 if res.failed else 0


def workers_default() -> int:
    return os.cpu_count() or 1
