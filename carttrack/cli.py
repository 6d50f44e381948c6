"""The command line. It only parses arguments, calls the library and turns known
errors into one-line messages with a non-zero exit status."""
from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from . import cli_maps
from .errors import CarttrackError

log = logging.getLogger("carttrack")

DATA_ENV = "CARTTRACK_DATA"


def _video_id(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"VIDEO must be a video number (e.g. 4), got {s!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError("VIDEO must be a non-negative number")
    return v


def _common(p: argparse.ArgumentParser, data: bool = True) -> None:
    if data:
        p.add_argument("--data", type=Path, default=None,
                       help=f"EgoCart-style dataset folder (default: ${DATA_ENV})")
    p.add_argument("--cache", type=Path, default=None,
                   help="cache folder for features and models (default: the user's cache directory, "
                        "or $CARTTRACK_CACHE)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _verify_args(p: argparse.ArgumentParser, compare: bool = False) -> None:
    p.add_argument("--no-verify", action="store_true",
                   help="no geometric verification of the retrieval candidates (on by default for the "
                        "retrieval localizers cnn, fisher, triplet, posenet-nn)")
    p.add_argument("--verify-config", type=Path, default=None,
                   help="verification / camera / local-feature config TOML (default: configs/verify.toml's values)")
    if compare:
        p.add_argument("--compare-verify", action="store_true",
                       help="evaluate the retrieval localizers both with and without verification in one run "
                            "(verified methods are named LOCALIZER+verify[+TRACKER])")
    p.add_argument("--no-odometry", action="store_true",
                   help="no visual odometry between consecutive frames for the tracker (on by default)")
    p.add_argument("--odometry-config", type=Path, default=None,
                   help="visual odometry config TOML (default: configs/odometry.toml's values)")
    if compare:
        p.add_argument("--compare-odometry", action="store_true",
                       help="run the trackers both without and with visual odometry in one run "
                            "(with odometry named ...+odom+TRACKER)")


def build_parser() -> argparse.ArgumentParser:
    from .localizers.registry import LOCALIZER_NAMES
    from .methods import TRACKER_OPTIONS
    from .trackers import TRACKER_NAMES
    ap = argparse.ArgumentParser(prog="carttrack", description="Where is the shopping cart? "
                                 "3-DOF localization and tracking from a cart camera.")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="localize and track one video end to end")
    p.add_argument("video", type=_video_id, metavar="VIDEO", nargs="?", default=None,
                   help="video number of the dataset, e.g. 4 (or --map with --frames for new footage)")
    p.add_argument("--out", type=Path, default=None, help="trajectory file (default: trajectory_VIDEO.csv, .tum with "
                   "--format tum)")
    p.add_argument("--localizer", choices=LOCALIZER_NAMES, default="cnn")
    p.add_argument("--tracker", choices=TRACKER_OPTIONS, default=_default_tracker(TRACKER_NAMES),
                   help="a tracker, or tc: the paper's 4 m temporal-constraint search, untracked")
    p.add_argument("--k", type=cli_maps.positive_int, default=None, help="candidates per frame (default 10; with --map: "
                   "the map's)")
    p.add_argument("--config", type=Path, default=None, help="tracker config TOML (default: configs/TRACKER.toml)")
    p.add_argument("--plot", type=Path, default=None, help="also draw the trajectory to this PNG "
                   "(on the synthetic store: drawn by default beside --out)")
    p.add_argument("--no-plot", action="store_true", help="no plot, even on the synthetic store")
    p.add_argument("--synthetic-size", choices=("small", "default"), default="default",
                   help="size of the built-in synthetic store used when no dataset is given")
    cli_maps.add_run_options(p)  # storemap (issue 14): --map, --frames, --every, --format
    p.add_argument("--cnn-precision", choices=("float32", "int8"), default="float32",
                   help="int8: localizer cnn's network quantized to int8, calibrated on frames of the reference "
                        "videos (~1.8x less CPU; accuracy in evaluation/results_speed.md; own feature cache); "
                        "on x86 CPUs without VNNI ONNX Runtime's int8 kernels saturate and the model is rejected")
    _verify_args(p)
    cli_maps.add_covariance_arg(p)
    _common(p)

    p = sub.add_parser("evaluate", help="leave-one-video-out over the labelled videos")
    p.add_argument("--out-dir", type=Path, default=Path("carttrack-eval"), help="reports folder")
    p.add_argument("--localizers", default="cnn", help=f"comma-separated, from {','.join(LOCALIZER_NAMES)}")
    p.add_argument("--trackers", default=",".join(TRACKER_OPTIONS),
                   help=f"comma-separated, from {','.join(TRACKER_OPTIONS)} (default: all)")
    p.add_argument("--videos", default=None, help="comma-separated test videos (default: every labelled video)")
    p.add_argument("--k", type=cli_maps.positive_int, default=10)
    p.add_argument("--config-dir", type=Path, default=None, help="folder of TRACKER.toml configs")
    p.add_argument("--no-plots", action="store_true")
    _verify_args(p, compare=True)
    cli_maps.add_covariance_arg(p)
    _common(p)

    p = sub.add_parser("smooth", help="track the per-frame predictions of any localizer (a CSV)")
    p.add_argument("input", type=Path, metavar="IN.csv", help="predictions: header with name or t, x,y, "
                   "u,v or theta; optional score, rank, cov_xx,cov_xy,cov_yy,sigma_heading_rad")
    p.add_argument("--out", type=Path, required=True, help="trajectory CSV to write")
    p.add_argument("--tracker", choices=TRACKER_NAMES, default=_default_tracker(TRACKER_NAMES))
    p.add_argument("--config", type=Path, default=None, help="tracker config TOML")
    p.add_argument("--map-data", type=Path, default=None,
                   help="optional EgoCart-style dataset whose labelled poses give the store map prior")
    cli_maps.add_format(p, "input (tum: also from a .tum/.txt IN) and output trajectory")  # storemap (issue 14)
    _common(p, data=False)

    p = sub.add_parser("lowerbound", help="Table I: optimal-nearest-neighbour errors, leave-one-video-out")
    _common(p)
    cli_maps.add_parsers(sub, _common, _verify_args, TRACKER_OPTIONS, _default_tracker(TRACKER_NAMES))  # issue 14
    return ap


def _default_tracker(names) -> str:
    for n in ("smoother", "pf", "none"):
        if n in names:
            return n
    return names[0]


def _dataset(args, allow_synthetic: bool = False):
    """The dataset of a command: --data, else $CARTTRACK_DATA, else (for ``run``) the
    built-in synthetic store, generated into the cache on first use."""
    from .data import load_dataset
    root = args.data or (Path(os.environ[DATA_ENV]) if os.environ.get(DATA_ENV) else None)
    if root is not None:
        return load_dataset(root), f"dataset {root}", None
    if not allow_synthetic:
        raise CarttrackError(f"no dataset: give --data DIR or set {DATA_ENV}")
    from .cache import default_cache_dir
    from .synthetic import SyntheticConfig, ensure_synthetic_store, synthetic_store_path
    cfg = SyntheticConfig(size=args.synthetic_size, seed=args.seed)
    cache = args.cache or default_cache_dir()
    existed = (synthetic_store_path(cache, cfg) / ".complete").is_file()
    root = ensure_synthetic_store(cache, cfg, progress=not args.no_progress)
    how = "reused" if existed else "generated"
    return (load_dataset(root), f"built-in synthetic store ({cfg.size}, seed {cfg.seed}; no --data and no "
            f"${DATA_ENV}), {how} at {root}", cfg)


def _split(s: str, allowed, what: str) -> list[str]:
    items = [x.strip() for x in s.split(",") if x.strip()]
    bad = [x for x in items if x not in allowed]
    if bad or not items:
        raise CarttrackError(f"unknown {what} {', '.join(bad) or '(none given)'}; choose from {', '.join(allowed)}")
    return items


def _check_tracker_options(tracker: str, config: Path | None, k: int | None, localizer: str | None = None) -> None:
    """Before any work: the config is read and validated, an option the tracker would
    ignore is an error (``--config`` with a tracker that has none; ``--k`` above the
    config's ``measurement.top_k``), and a tracker that cannot run on the localizer too."""
    from .config import CONFIG_CLASSES, load_config
    if localizer is not None:
        from .methods import Method
        why = Method.from_option(localizer, tracker).not_applicable()
        if why:
            raise CarttrackError(f"--tracker {tracker} cannot run on --localizer {localizer}: {why}")
    if tracker not in CONFIG_CLASSES:
        if config is not None:
            raise CarttrackError(f"--config {config} has no effect with --tracker {tracker} (trackers with a config: "
                                 f"{', '.join(CONFIG_CLASSES)})")
        return
    cfg = load_config(tracker, config)
    top_k = cfg.measurement.top_k
    if k is not None and k > top_k:
        raise CarttrackError(f"--k {k} is more than measurement.top_k = {top_k} of the {tracker} config "
                             f"({config or 'defaults'}): the tracker would use only {top_k} candidates per frame; "
                             f"lower --k or raise measurement.top_k with --config")


def _check_outputs(files=(), folders=()) -> None:
    """Before any work: every output file and folder can be written."""
    from .cache import check_output_dir, check_output_file
    for what, p in folders:
        if p is not None:
            check_output_dir(p, what)
    for what, p in files:
        if p is not None:
            check_output_file(p, what)


def cmd_run(args) -> int:
    from .cache import default_cache_dir
    from .io import write_trajectory_as
    from .methods import Method, calibration_note
    from .metrics import error_stats
    from .run import run_video
    if args.cnn_precision != "float32" and args.localizer != "cnn":
        raise CarttrackError(f"--cnn-precision {args.cnn_precision} is for --localizer cnn only")
    if args.map is not None or args.frames is not None or args.every is not None:  # storemap (issue 14)
        if args.cnn_precision != "float32":
            raise CarttrackError("--cnn-precision int8 is not available with --map (the map holds float32 features)")
        return cli_maps.cmd_run_map(args, _check_outputs, _check_tracker_options, _dataset, _plot_map_run)
    if args.video is None:
        raise CarttrackError("give VIDEO (a video number of --data), or --map STORE.ctmap --frames PATH")
    args.k = 10 if args.k is None else args.k
    out = args.out or Path(f"trajectory_{args.video}.{'tum' if args.format == 'tum' else 'csv'}")
    cache = args.cache or default_cache_dir()
    _check_outputs([("trajectory", out), ("plot", args.plot)], [("cache folder", cache)])
    _check_tracker_options(args.tracker, args.config, args.k, args.localizer)
    ds, origin, synth = _dataset(args, allow_synthetic=True)
    print(f"data: {origin}")
    if args.plot is None and synth is not None and not args.no_plot:
        _check_outputs([("plot", out.with_suffix(".png"))])
    res = run_video(ds, args.video, args.localizer, args.tracker, args.k, cache, args.seed, args.config,
                    progress=not args.no_progress, verify=False if args.no_verify else None,
                    verify_config=args.verify_config, odometry=not args.no_odometry,
                    odometry_config=args.odometry_config, calibrate_covariance=not args.no_calibrate_covariance,
                    cnn_precision=args.cnn_precision)
    write_trajectory_as(out, res.trajectory, args.format)
    ev = res.measurements.evidence
    verified = ("off" if ev is None else f"on ({100 * ev.verified.any(axis=1).mean():.1f}% of frames with a verified "
                f"candidate, {100 * ev.refined.mean():.1f}% refined from bearings)")
    print(f"video {args.video}: {len(res.trajectory)} frames, localizer={args.localizer} tracker={args.tracker}, "
          f"verification {verified}, "
          f"reference videos {','.join(str(v.video_id) for v in res.reference)}")
    if Method.from_option(args.localizer, args.tracker).tracks:
        from .uncertainty import calibration_line
        print("calibration: " + calibration_note(args.localizer))
        print(calibration_line(None if args.no_calibrate_covariance else res.cov_calibration))
    truth = res.video
    if not truth.labelled and synth is not None:
        from .synthetic import ground_truth_video
        truth = ground_truth_video(synth, res.video)
        print("(unlabelled video of the synthetic store: scored against the generator's true poses)")
    if truth.labelled:
        print("errors: " + error_stats(res.trajectory, truth).summary())
        if res.trajectory.cov is not None:
            from .uncertainty import CoverageStats
            print("uncertainty: " + CoverageStats.of(res.trajectory, truth.pos_m, truth.heading_rad).summary())
    else:
        print("errors: video is unlabelled (no ground truth)")
    print(f"trajectory written to {out}")
    if args.plot is None and synth is not None and not args.no_plot:
        args.plot = out.with_suffix(".png")
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
        from .plot import ELLIPSES_EVERY, plot_trajectory, save_figure
        fig, ax = plt.subplots(figsize=(10, 5))
        plot_trajectory(ax, res.trajectory, truth.pos_m, np.concatenate([v.pos_m for v in res.reference]),
                        ellipses_every=ELLIPSES_EVERY if res.trajectory.cov is not None else 0)
        ax.set_title(f"video {args.video}: {args.localizer} + {args.tracker}")
        save_figure(fig, args.plot)
        plt.close(fig)
        print(f"plot written to {args.plot}")
    return 0


def cmd_evaluate(args) -> int:
    import datetime
    import platform
    from .cache import default_cache_dir
    from .config import CONFIG_CLASSES
    from .localizers.registry import LOCALIZER_NAMES
    from .methods import TC_OPTION, TRACKER_OPTIONS, Method
    from .protocol import evaluate_lovo, tracker_config_path
    from .reports import markdown_table, write_reports
    locs = _split(args.localizers, LOCALIZER_NAMES, "localizer")
    trks = _split(args.trackers, TRACKER_OPTIONS, "tracker")
    cache = args.cache or default_cache_dir()
    _check_outputs(folders=[("reports folder", args.out_dir), ("cache folder", cache)])
    if args.config_dir is not None and not args.config_dir.is_dir():
        raise CarttrackError(f"--config-dir {args.config_dir}: not a folder")
    if not any(t in CONFIG_CLASSES for t in trks) and args.config_dir is not None:
        raise CarttrackError(f"--config-dir has no effect with --trackers {args.trackers} (trackers with a config: "
                             f"{', '.join(CONFIG_CLASSES)})")
    for t in trks:
        if t in CONFIG_CLASSES and any(Method.from_option(lo, t).not_applicable() is None for lo in locs):
            _check_tracker_options(t, tracker_config_path(args.config_dir, t), args.k)
    videos = None
    if args.videos:
        try:
            videos = [int(v) for v in args.videos.split(",")]
        except ValueError:
            raise CarttrackError(f"--videos must be comma-separated numbers, got {args.videos!r}") from None
    if args.compare_verify and args.no_verify:
        raise CarttrackError("--compare-verify and --no-verify exclude each other")
    verify = "both" if args.compare_verify else (False if args.no_verify else None)
    if args.compare_odometry and args.no_odometry:
        raise CarttrackError("--compare-odometry and --no-odometry exclude each other")
    odometry = "both" if args.compare_odometry else not args.no_odometry
    ds, origin, _ = _dataset(args)
    ev = evaluate_lovo(ds, locs, trks, args.k, cache, args.seed, videos,
                       args.config_dir, progress=not args.no_progress, verify=verify,
                       verify_config=args.verify_config, odometry=odometry, odometry_config=args.odometry_config,
                       calibrate_covariance=not args.no_calibrate_covariance)
    for line in ev.notes + ev.skipped:
        print(line)
    baseline = Method.from_option(locs[0], TC_OPTION).name() if TC_OPTION in trks else None
    header = (f"# carttrack evaluate\n\n- command: `carttrack {' '.join(sys.argv[1:])}`\n- data: {origin}\n"
              f"- machine: {platform.node()} ({os.cpu_count()} CPUs, {platform.processor() or platform.machine()})\n"
              f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}\n\n")
    paths = write_reports(ev, args.out_dir, baseline, header, plots=not args.no_plots)
    print(markdown_table(ev, baseline, with_fps=True))
    print("reports: " + ", ".join(str(p) for p in paths.values()))
    return 0


def cmd_lowerbound(args) -> int:
    import numpy as np
    from .metrics import lower_bound_errors, lower_bound_rows
    from .paper import SPLIT_NOTE, TABLE_I
    from .protocol import lovo_folds
    ds, origin, _ = _dataset(args)
    pooled = {}
    print(f"data: {origin}; leave-one-video-out over videos {','.join(map(str, ds.labelled_ids))}")
    for video, refs in lovo_folds(ds):
        lb = lower_bound_errors(video.pos_m, video.heading_rad, np.concatenate([r.pos_m for r in refs]),
                                np.concatenate([r.heading_rad for r in refs]))
        for a, (pe, oe) in lb.items():
            pooled.setdefault(a, ([], []))
            pooled[a][0].append(pe)
            pooled[a][1].append(oe)
    rows = lower_bound_rows({a: (np.concatenate(p), np.concatenate(o)) for a, (p, o) in pooled.items()})
    print("Table I (d = alpha*d_p[m] + (1-alpha)*d_o[rad], the paper's Eq. 1), all frames pooled; "
          "errors in m and deg; the paper's Table I beside ours")
    print(f"{'alpha':>5}  {'mean pos (m)':>12}  {'mean ori (deg)':>14}  {'median pos (m)':>14}  "
          f"{'median ori (deg)':>16}  {'paper mean pos':>14}  {'paper mean ori':>14}")
    for r in rows:
        pp = TABLE_I.get(round(r.alpha, 1))
        paper_cols = f"{pp[0]:14.2f}  {pp[1]:14.2f}" if pp else f"{'-':>14}  {'-':>14}"
        print(f"{r.alpha:5.1f}  {r.mean_pos_err_m:12.3f}  {r.mean_ori_err_deg:14.2f}  {r.median_pos_err_m:14.3f}  "
              f"{r.median_ori_err_deg:16.2f}  {paper_cols}")
    print(SPLIT_NOTE)
    return 0


def cmd_smooth(args) -> int:
    import numpy as np
    from .data import load_dataset
    from .io import TUM_SUFFIXES, read_predictions, read_tum_predictions, write_trajectory_as
    from .trackers import StoreContext, make_tracker
    _check_outputs([("trajectory", args.out)])
    _check_tracker_options(args.tracker, args.config, None)
    tum_in = args.format == "tum" or args.input.suffix.lower() in TUM_SUFFIXES  # storemap (issue 14)
    meas = read_tum_predictions(args.input) if tum_in else read_predictions(args.input)
    if args.tracker != "none":
        from .config import load_config
        top_k = load_config(args.tracker, args.config).measurement.top_k
        if meas.k > top_k:
            log.warning("%s has up to %d candidates per frame; the %s tracker uses the first %d "
                        "(measurement.top_k of its config)", args.input, meas.k, args.tracker, top_k)
    if args.map_data is not None:
        ds = load_dataset(args.map_data)
        refs = [ds.video(v) for v in ds.labelled_ids]
        if not refs:
            raise CarttrackError(f"{args.map_data}: no labelled video to build the store map from")
        ctx = StoreContext(np.concatenate([v.pos_m for v in refs]), np.concatenate([v.heading_rad for v in refs]),
                           [], args.config, args.seed)
    else:
        ctx = StoreContext(np.zeros((0, 2)), np.zeros(0), [], args.config, args.seed)
    traj = make_tracker(args.tracker, ctx).track(meas)
    write_trajectory_as(args.out, traj, args.format)
    print(f"{args.input}{' (TUM)' if tum_in else ''}: {len(meas)} frames, up to {meas.k} candidates each; "
          f"tracker={args.tracker}"
          f"{'' if args.map_data is None else f', map from {args.map_data}'}")
    print(f"trajectory written to {args.out}")
    return 0


def _plot_map_run(path, res, truth_pos_m, title) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from .plot import ELLIPSES_EVERY, plot_trajectory, save_figure
    fig, ax = plt.subplots(figsize=(10, 5))
    plot_trajectory(ax, res.trajectory, truth_pos_m, np.concatenate([v.pos_m for v in res.reference]),
                    ellipses_every=ELLIPSES_EVERY if res.trajectory.cov is not None else 0)
    ax.set_title(title)
    save_figure(fig, path)
    plt.close(fig)


COMMANDS = {"run": cmd_run, "smooth": cmd_smooth, "evaluate": cmd_evaluate, "lowerbound": cmd_lowerbound,
            # storemap (issue 14)
            "map": lambda a: cli_maps.cmd_map(a, _check_outputs, _dataset),
            "batch": lambda a: cli_maps.cmd_batch(a, _check_outputs, _check_tracker_options)}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.verbose:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    else:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return COMMANDS[args.command](args)
    except CarttrackError as e:
        print(f"carttrack: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("carttrack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
