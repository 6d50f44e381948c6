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

from .cache import atomic_write_text
from .data import Dataset
from .evaluation import frame_errors, lovo_folds, stats_from_errors
from .localizers.registry import make_localizer
from .measurement import Trajectory
from .pipeline import make_geometry, store_context, verify_default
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


def verified_fold(fold: FoldLocalization, geometry, video, refs) -> FoldLocalization:
    """The fold's measurements (and temporal-constraint ones) geometrically verified."""
    return replace(fold, meas=geometry.verify(fold.meas, video, refs),
                   tc=None if fold.tc is None else geometry.verify(fold.tc, video, refs))


def evaluate_lovo(dataset: Dataset, localizers=("cnn",), trackers=("none", "tc"), k: int = 10,
                  cache_dir: Path | None = None, seed: int = 0, videos: list[int] | None = None,
                  config_dir: Path | None = None, progress: bool = False, calibrate: bool = True,
                  localize_fold=None, verify=None, verify_config: Path | None = None,
                  geometry=None) -> Evaluation:
    """``calibrate=False`` gives the trackers no calibration pairs: they use their config's
    default measurement scales (cheap for localizers that must be retrained per pair).

    ``localize_fold(lname, video, refs, with_tc=...) -> FoldLocalization`` replaces the
    default fit-and-localize step (e.g. to read measurements cached by a benchmark).

    ``verify`` (see :func:`verify_modes`): geometric verification of the retrieval
    candidates, of the query's and of every calibration pair's, with the camera
    calibrated on the fold's reference videos; ``verify_config`` its TOML, or a ready
    ``geometry`` (:class:`carttrack.geometry.service.GeometricVerification`, shared, so
    its timings can be read afterwards). With ``"both"`` the verified methods are named
    ``LOCALIZER+verify[+TRACKER]``."""
    ev = Evaluation()
    runs = [(lname, v) for lname in localizers for v in verify_modes(lname, verify)]
    if geometry is None and any(v for _, v in runs):
        geometry = make_geometry(cache_dir, verify_config, progress, seed)
    for video, refs in lovo_folds(dataset, videos):
        ev.ref_pos_m[video.video_id] = np.concatenate([r.pos_m for r in refs])
        ev.gt_pos_m[video.video_id] = video.pos_m
        lb = lower_bound_errors(video.pos_m, video.heading_rad, ev.ref_pos_m[video.video_id],
                                np.concatenate([r.heading_rad for r in refs]))
        for a, (pe, oe) in lb.items():
            old = ev.lower_bound.get(a)
            ev.lower_bound[a] = (pe, oe) if old is None else (np.concatenate([old[0], pe]), np.concatenate([old[1], oe]))
        folds = {}
        for lname, verified in runs:
            with_tc = "tc" in trackers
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
            for tname in trackers:
                if tname == "tc":
                    traj, secs = fold.tc.best(), fold.tc_seconds
                elif tname == "none":
                    traj, secs = fold.meas.best(), fold.seconds
                else:
                    if ctx is None:
                        ctx = store_context(lname, refs, cache_dir, k, seed, calibrate=calibrate, progress=progress,
                                            geometry=geometry if verified else None)
                    cfg = Path(config_dir) / f"{tname}.toml" if config_dir is not None else None
                    ctx.config_path = cfg if cfg is not None and cfg.is_file() else None
                    tracker = make_tracker(tname, ctx)
                    t0 = time.perf_counter()
                    traj = tracker.track(fold.meas)
                    secs = time.perf_counter() - t0
                pe, oe = frame_errors(traj, video)
                r = MethodResult(method_name(label, tname), video.video_id, pe, oe, secs, traj)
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


def lower_bound_markdown(ev: Evaluation) -> str:
    out = ["| alpha | mean pos (m) | mean ori (deg) | median pos (m) | median ori (deg) |", "|---|---|---|---|---|"]
    for r in lower_bound_rows(ev.lower_bound):
        out.append(f"| {r.alpha:.1f} | {r.mean_pos_err_m:.3f} | {r.mean_ori_err_deg:.2f} | "
                   f"{r.median_pos_err_m:.3f} | {r.median_ori_err_deg:.2f} |")
    return "\n".join(out) + "\n"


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
    md = header + "## Leave-one-video-out\n\n" + markdown_table(ev, baseline, with_fps=True)
    md += "\n## Lower bound (optimal nearest neighbour, Eq. 1, d_o in degrees)\n\n" + lower_bound_markdown(ev)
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
