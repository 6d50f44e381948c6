"""Leave-one-video-out evaluation of localizers and trackers, and its reports.

Every method of one run sees the same frames and the same measurements: for each
fold the localizer is fitted once on the reference videos, the query video is
localized once, and every tracker consumes those same measurements.

Overall statistics pool the frames of all folds (a long video weighs more).
"""
from __future__ import annotations

import csv
import io
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import paper
from .cache import atomic_write_text
from .config import CONFIG_FILES, load_config
from .data import Dataset
from .evaluation import frame_errors, lovo_folds, stats_from_errors
from .localizers.registry import REGRESSION_NAMES, make_localizer
from .measurement import Trajectory
from .pipeline import CALIBRATED_LOCALIZERS, make_geometry, make_odometry, store_context, verify_default
from .pose import lower_bound_errors, lower_bound_rows
from .trackers import make_tracker

log = logging.getLogger(__name__)


@dataclass
class MethodResult:
    method: str
    video: int
    pe: np.ndarray
    oe: np.ndarray
    seconds: float
    trajectory: Trajectory

    @property
    def fps(self) -> float:
        return len(self.pe) / self.seconds if self.seconds > 0 else float("inf")


@dataclass
class Evaluation:
    results: list[MethodResult] = field(default_factory=list)
    lower_bound: dict = field(default_factory=dict)  # alpha -> (pe, oe) pooled over folds
    ref_pos_m: dict = field(default_factory=dict)    # video -> reference positions of its fold
    gt_pos_m: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)      # methods not run, with the reason
    notes: list = field(default_factory=list)        # calibration policy and configs, for the reports

    @property
    def methods(self) -> list[str]:
        return list(dict.fromkeys(r.method for r in self.results))

    @property
    def videos(self) -> list[int]:
        return sorted({r.video for r in self.results})

    def get(self, method: str, video: int) -> MethodResult:
        return next(r for r in self.results if r.method == method and r.video == video)

    def stats(self, method: str, video: int | None = None) -> dict:
        rs = [r for r in self.results if r.method == method and (video is None or r.video == video)]
        s = stats_from_errors(np.concatenate([r.pe for r in rs]), np.concatenate([r.oe for r in rs]))
        n = sum(len(r.pe) for r in rs)
        s["fps"] = n / sum(r.seconds for r in rs) if sum(r.seconds for r in rs) > 0 else float("inf")
        return s


def method_name(localizer: str, tracker: str) -> str:
    return localizer if tracker == "none" else f"{localizer}+{tracker}"


def calibrates(localizer: str, calibrate: bool | None = None) -> bool:
    """The one calibration policy of ``run`` and ``evaluate``: the trackers' measurement
    scales are calibrated from leave-one-video-out pairs inside the reference set for the
    localizers in ``CALIBRATED_LOCALIZERS`` (cheap: cached features); the trained
    localizers would need four extra trainings per fold, so their trackers use the
    config's default scales. ``calibrate`` True/False forces it for every localizer."""
    return localizer in CALIBRATED_LOCALIZERS if calibrate is None else bool(calibrate)


def calibration_note(localizer: str, calibrate: bool | None = None) -> str:
    """One line for the outputs: how the trackers on ``localizer`` got their scales."""
    if calibrates(localizer, calibrate):
        return (f"trackers on {localizer}: measurement scales calibrated on the reference videos "
                "(each localized against the others)")
    return (f"trackers on {localizer}: the config's default measurement scales (no calibration: "
            + ("it would retrain the localizer per reference video)" if calibrate is None else "calibration off)"))


def not_applicable(localizer: str, tracker: str) -> str | None:
    """Why ``tracker`` cannot run on ``localizer`` (None when it can)."""
    if tracker == "tc" and localizer in REGRESSION_NAMES:
        return (f"tc (the 4 m temporal constraint) searches a retrieval index; {localizer} is a regressor")
    return None


def tracker_config_path(config_dir: Path | None, tracker: str) -> Path | None:
    """``config_dir``'s file for ``tracker`` (fixedlag reads smoother.toml, as everywhere), or None
    when there is no folder, no such file, or the tracker has no config."""
    if config_dir is None or tracker not in CONFIG_FILES:
        return None
    p = Path(config_dir) / CONFIG_FILES[tracker]
    return p if p.is_file() else None


@dataclass
class FoldLocalization:
    """What one localizer gives for one fold's query video: the per-frame
    measurements, optionally their temporal-constraint variant, and the wall time
    each took."""
    meas: object  # Measurements
    seconds: float
    tc: object | None = None  # Measurements of the 4 m search, when asked for
    tc_seconds: float = 0.0


def fit_and_localize(lname: str, video, refs, *, with_tc: bool, k: int = 10, cache_dir: Path | None = None,
                     seed: int = 0, progress: bool = False) -> FoldLocalization:
    """The default fold localization: fit ``lname`` on ``refs`` and localize ``video``."""
    loc = make_localizer(lname, cache_dir, k=k, progress=progress, seed=seed).fit(refs)
    t0 = time.perf_counter()
    meas = loc.localize(video)
    out = FoldLocalization(meas, time.perf_counter() - t0)
    if with_tc:
        t0 = time.perf_counter()
        out.tc = loc.localize_tc(video)
        out.tc_seconds = time.perf_counter() - t0
    return out


def verify_modes(localizer: str, verify) -> tuple[bool, ...]:
    """The verification settings a localizer is evaluated with: ``verify`` None (on for
    the retrieval localizers), True, False, or ``"both"`` (verified and not, compared in
    one run; retrieval localizers only)."""
    if verify == "both":
        return (False, True) if verify_default(localizer, None) else (False,)
    return (verify_default(localizer, verify),)


def odometry_modes(odometry) -> tuple[bool, ...]:
    """The odometry settings the trackers are evaluated with: ``odometry`` None or True
    (on, the default), False, or ``"both"`` (without and with, compared in one run)."""
    if odometry == "both":
        return (False, True)
    return (odometry is None or bool(odometry),)


def verified_fold(fold: FoldLocalization, geometry, video, refs) -> FoldLocalization:
    """The fold's measurements (and temporal-constraint ones) geometrically verified."""
    return replace(fold, meas=geometry.verify(fold.meas, video, refs),
                   tc=None if fold.tc is None else geometry.verify(fold.tc, video, refs))


def evaluate_lovo(dataset: Dataset, localizers=("cnn",), trackers=("none", "tc"), k: int = 10,
                  cache_dir: Path | None = None, seed: int = 0, videos: list[int] | None = None,
                  config_dir: Path | None = None, progress: bool = False, calibrate: bool | None = None,
                  localize_fold=None, verify=None, verify_config: Path | None = None,
                  geometry=None, odometry=None, visual_odometry=None,
                  odometry_config: Path | None = None) -> Evaluation:
    """``calibrate``: None = the policy of :func:`calibrates` (the same as ``run``'s); True or
    False forces calibration pairs on or off for every localizer (off: the config's
    default measurement scales). A tracker that does not apply to a localizer (``tc`` on a
    regressor) is skipped up front and listed in ``Evaluation.skipped``.

    ``localize_fold(lname, video, refs, with_tc=...) -> FoldLocalization`` replaces the
    default fit-and-localize step (e.g. to read measurements cached by a benchmark).

    ``verify`` (see :func:`verify_modes`): geometric verification of the retrieval
    candidates, of the query's and of every calibration pair's, with the camera
    calibrated on the fold's reference videos; ``verify_config`` its TOML, or a ready
    ``geometry`` (:class:`carttrack.geometry.service.GeometricVerification`, shared, so
    its timings can be read afterwards). With ``"both"`` the verified methods are named
    ``LOCALIZER+verify[+TRACKER]``.

    ``odometry`` (see :func:`odometry_modes`): visual odometry between consecutive frames
    for the trackers (of the query and of every calibration pair), on by default;
    ``visual_odometry`` a ready :class:`carttrack.geometry.odometry.VisualOdometry`
    (default: built from ``odometry_config``, a TOML, or the defaults). With ``"both"`` the trackers run without and
    with it on the same measurements, the latter named ``...+odom+TRACKER``; ``none`` and
    ``tc`` do not use odometry and are listed once."""
    ev = Evaluation()
    plan = {}
    for lname in localizers:
        plan[lname] = []
        for tname in trackers:
            why = not_applicable(lname, tname)
            if why is None:
                plan[lname].append(tname)
            else:
                ev.skipped.append(f"{method_name(lname, tname)}: skipped, {why}")
                log.warning("%s", ev.skipped[-1])
        if any(t not in ("none", "tc") for t in plan[lname]):
            ev.notes.append(calibration_note(lname, calibrate))
    for tname in dict.fromkeys(t for ts in plan.values() for t in ts):
        if tname in CONFIG_FILES:
            cfg = tracker_config_path(config_dir, tname)
            load_config(tname, cfg)  # a broken file fails here, before any work
            if config_dir is not None:
                ev.notes.append(f"{tname}: config {cfg}" if cfg is not None else
                                f"{tname}: defaults (no {CONFIG_FILES[tname]} in {config_dir})")
    runs = [(lname, v) for lname in localizers for v in verify_modes(lname, verify)]
    if geometry is None and any(v for _, v in runs):
        geometry = make_geometry(cache_dir, verify_config, progress, seed)
    odo_modes = odometry_modes(odometry)
    needs_odometry = any(o for o in odo_modes) and any(t not in ("none", "tc") for ts in plan.values() for t in ts)
    if visual_odometry is None and needs_odometry:
        visual_odometry = make_odometry(cache_dir, odometry_config, progress, seed)
    for video, refs in lovo_folds(dataset, videos):
        ev.ref_pos_m[video.video_id] = np.concatenate([r.pos_m for r in refs])
        ev.gt_pos_m[video.video_id] = video.pos_m
        lb = lower_bound_errors(video.pos_m, video.heading_rad, ev.ref_pos_m[video.video_id],
                                np.concatenate([r.heading_rad for r in refs]))
        for a, (pe, oe) in lb.items():
            old = ev.lower_bound.get(a)
            ev.lower_bound[a] = (pe, oe) if old is None else (np.concatenate([old[0], pe]), np.concatenate([old[1], oe]))
        folds = {}
        vo_query = None
        if needs_odometry:
            vo_query = visual_odometry.estimate(video, refs)
        for lname, verified in runs:
            with_tc = "tc" in plan[lname]
            if lname in folds:  # the same fold localization, verified this time
                fold = folds[lname]
            elif localize_fold is None:
                fold = fit_and_localize(lname, video, refs, with_tc=with_tc, k=k, cache_dir=cache_dir, seed=seed,
                                        progress=progress)
            else:
                fold = localize_fold(lname, video, refs, with_tc=with_tc)
            folds[lname] = fold
            if verified:
                fold = verified_fold(fold, geometry, video, refs)
            label = f"{lname}+verify" if verified and verify == "both" else lname
            ctx = None
            for odo in odo_modes:
                for tname in plan[lname]:
                    if tname in ("none", "tc") and odo != odo_modes[0]:
                        continue  # they do not use odometry: listed once
                    if tname == "tc":
                        traj, secs = fold.tc.best(), fold.tc_seconds
                    elif tname == "none":
                        traj, secs = fold.meas.best(), fold.seconds
                    else:
                        if ctx is None:  # calibration pairs with odometry (dropped again when it is off)
                            ctx = store_context(lname, refs, cache_dir, k, seed, calibrate=calibrates(lname, calibrate),
                                                progress=progress, geometry=geometry if verified else None,
                                                odometry=visual_odometry if needs_odometry else None)
                        tctx = ctx if odo else replace(ctx, calibration=[(replace(m, odometry=None), v)
                                                                         for m, v in ctx.calibration])
                        tctx.config_path = tracker_config_path(config_dir, tname)
                        tracker = make_tracker(tname, tctx)
                        meas = replace(fold.meas, odometry=vo_query if odo else None)
                        t0 = time.perf_counter()
                        traj = tracker.track(meas)
                        secs = time.perf_counter() - t0
                    pe, oe = frame_errors(traj, video)
                    mlabel = f"{label}+odom" if odo and odometry == "both" and tname not in ("none", "tc") else label
                    r = MethodResult(method_name(mlabel, tname), video.video_id, pe, oe, secs, traj)
                    ev.results.append(r)
                    log.info("video %d %s: pe_mean=%.3f oe_mean=%.2f (%.0f frames/s)", video.video_id, r.method,
                             pe.mean(), oe.mean(), r.fps)
    return ev


TABLE_COLS = [("pe_mean", "mean pos (m)", "{:.3f}"), ("pe_median", "median pos (m)", "{:.3f}"),
              ("pe_p95", "p95 pos (m)", "{:.3f}"), ("pe_max", "max pos (m)", "{:.2f}"),
              ("oe_mean", "mean ori (deg)", "{:.2f}"), ("oe_median", "median ori (deg)", "{:.2f}"),
              ("frac_pe_over_2m", "> 2 m (%)", "{:.2%}")]


def table_rows(ev: Evaluation, baseline: str | None = None) -> list[dict]:
    rows = []
    for video in ev.videos + [None]:
        for m in ev.methods:
            s = ev.stats(m, video)
            row = {"video": "all" if video is None else str(video), "method": m, **s}
            if baseline and baseline in ev.methods:
                b = ev.stats(baseline, video)
                row[f"pe_mean_ratio_to_{baseline}"] = s["pe_mean"] / b["pe_mean"] if b["pe_mean"] > 0 else float("nan")
            rows.append(row)
    return rows


def markdown_table(ev: Evaluation, baseline: str | None = None, with_fps: bool = False) -> str:
    cols = list(TABLE_COLS)
    head = ["video", "method"] + [c[1] for c in cols]
    ratio_key = f"pe_mean_ratio_to_{baseline}" if baseline else None
    if baseline and baseline in ev.methods:
        head.append(f"mean pos / {baseline}")
    if with_fps:
        head.append("frames/s")
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in table_rows(ev, baseline):
        vals = [row["video"], row["method"]]
        for key, _, fmt in cols:
            vals.append(fmt.format(row[key]).replace("%", " %") if key == "frac_pe_over_2m" else fmt.format(row[key]))
        if ratio_key and ratio_key in row:
            vals.append(f"{row[ratio_key]:.2f}")
        if with_fps:
            vals.append(f"{row['fps']:.0f}")
        out.append("| " + " | ".join(vals) + " |")
    return "\n".join(out) + "\n"


def lower_bound_markdown(ev: Evaluation, with_paper: bool = True) -> str:
    """Table I of this evaluation (d_o in radians in Eq. 1, errors reported in m and deg),
    and the paper's Table I beside it."""
    rows = lower_bound_rows(ev.lower_bound)
    out = ["Eq. (1): d = alpha * d_p [m] + (1 - alpha) * d_o [rad] (the paper's definition); errors in m and deg.",
           "", "| alpha | mean pos (m) | mean ori (deg) | median pos (m) | median ori (deg) |", "|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r.alpha:.1f} | {r.mean_pos_err_m:.3f} | {r.mean_ori_err_deg:.2f} | "
                   f"{r.median_pos_err_m:.3f} | {r.median_ori_err_deg:.2f} |")
    text = "\n".join(out) + "\n"
    if with_paper:
        text += "\nThe paper's Table I next to ours. " + paper.SPLIT_NOTE + "\n\n" + paper.table_i_markdown(rows)
    return text


def paper_table_ii_markdown(ev: Evaluation) -> str:
    """The paper's Table II next to the methods of this evaluation that stand in for its rows."""
    ours = {m: ev.stats(m) for m in ev.methods}
    return paper.SPLIT_NOTE + "\n\n" + paper.table_ii_markdown(ours)


def csv_text(ev: Evaluation, baseline: str | None = None) -> str:
    rows = table_rows(ev, baseline)
    keys = list(rows[0].keys())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def write_reports(ev: Evaluation, out_dir: Path, baseline: str | None = None, header: str = "",
                  plots: bool = True) -> dict[str, Path]:
    """evaluate.md, evaluate.csv, fig5.png and per-video trajectory plots, written atomically."""
    out_dir = Path(out_dir)
    paths = {}
    md = header + "".join(f"- {n}\n" for n in ev.notes + ev.skipped) + ("\n" if ev.notes or ev.skipped else "")
    md += "## Leave-one-video-out\n\n" + markdown_table(ev, baseline, with_fps=True)
    md += "\n## Table II of the paper next to ours\n\n" + paper_table_ii_markdown(ev)
    md += "\n## Table I: lower bound (optimal nearest neighbour, Eq. 1)\n\n" + lower_bound_markdown(ev)
    paths["markdown"] = atomic_write_text(out_dir / "evaluate.md", md)
    paths["csv"] = atomic_write_text(out_dir / "evaluate.csv", csv_text(ev, baseline))
    if plots:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from .plot import plot_error_tradeoff, plot_trajectory, save_figure
        fig, ax = plt.subplots(figsize=(6, 4.5))
        pts = {m: (ev.stats(m)["pe_mean"], ev.stats(m)["oe_mean"]) for m in ev.methods}
        plot_error_tradeoff(ax, pts, lower_bound_rows(ev.lower_bound))
        ax.set_title("EgoCart leave-one-video-out (all labelled videos)")
        paths["fig5"] = save_figure(fig, out_dir / "fig5.png")
        plt.close(fig)
        for v in ev.videos:
            ms = ev.methods
            fig, axes = plt.subplots(len(ms), 1, figsize=(9, 4.2 * len(ms)), squeeze=False)
            for ax, m in zip(axes[:, 0], ms):
                r = ev.get(m, v)
                plot_trajectory(ax, r.trajectory, ev.gt_pos_m[v], ev.ref_pos_m[v], ellipses_every=15)
                ax.set_title(f"video {v}: {m} (mean pos err {r.pe.mean():.2f} m, max {r.pe.max():.1f} m)")
            paths[f"traj_{v}"] = save_figure(fig, out_dir / f"trajectories_video{v}.png")
            plt.close(fig)
    return paths
