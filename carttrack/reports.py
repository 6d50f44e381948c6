"""Reports of a leave-one-video-out :class:`~carttrack.protocol.Evaluation`: the
markdown and CSV tables, the paper's tables beside ours, and the plots."""
from __future__ import annotations

import csv
import io
from dataclasses import asdict
from pathlib import Path

from . import paper
from .cache import atomic_write_text
from .metrics import lower_bound_rows
from .protocol import Evaluation

TABLE_COLS = [("pos_mean_m", "mean pos (m)", "{:.3f}"), ("pos_median_m", "median pos (m)", "{:.3f}"),
              ("pos_p95_m", "p95 pos (m)", "{:.3f}"), ("pos_max_m", "max pos (m)", "{:.2f}"),
              ("ori_mean_deg", "mean ori (deg)", "{:.2f}"), ("ori_median_deg", "median ori (deg)", "{:.2f}"),
              ("frac_pos_over_2m", "> 2 m (%)", "{:.2%}")]


def table_rows(ev: Evaluation, baseline: str | None = None) -> list[dict]:
    """One row per (video, method), then the pooled rows (video "all"): the
    :class:`~carttrack.metrics.ErrorStats` fields, ``fps``, and with ``baseline`` the
    ratio of the mean position error to the baseline's."""
    rows = []
    for video in ev.videos + [None]:
        for m in ev.methods:
            s = ev.stats(m, video)
            row = {"video": "all" if video is None else str(video), "method": m, **asdict(s), "fps": ev.fps(m, video)}
            if baseline and baseline in ev.methods:
                b = ev.stats(baseline, video)
                row[f"pos_mean_ratio_to_{baseline}"] = (s.pos_mean_m / b.pos_mean_m if b.pos_mean_m > 0
                                                        else float("nan"))
            rows.append(row)
    return rows


def markdown_table(ev: Evaluation, baseline: str | None = None, with_fps: bool = False) -> str:
    cols = list(TABLE_COLS)
    head = ["video", "method"] + [c[1] for c in cols]
    ratio_key = f"pos_mean_ratio_to_{baseline}" if baseline else None
    if baseline and baseline in ev.methods:
        head.append(f"mean pos / {baseline}")
    if with_fps:
        head.append("frames/s")
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in table_rows(ev, baseline):
        vals = [row["video"], row["method"]]
        for key, _, fmt in cols:
            vals.append(fmt.format(row[key]).replace("%", " %") if key == "frac_pos_over_2m" else fmt.format(row[key]))
        if ratio_key and ratio_key in row:
            vals.append(f"{row[ratio_key]:.2f}")
        if with_fps:
            vals.append(f"{row['fps']:.0f}")
        out.append("| " + " | ".join(vals) + " |")
    return "\n".join(out) + "\n"


COVERAGE_COLS = [("pos_cover_68", "pos 68 %", "{:.1%}"), ("pos_cover_95", "pos 95 %", "{:.1%}"),
                 ("pos_nees_mean", "pos NEES mean", "{:.2f}"), ("pos_nees_median", "pos NEES median", "{:.2f}"),
                 ("heading_cover_68", "heading 68 %", "{:.1%}"), ("heading_cover_95", "heading 95 %", "{:.1%}"),
                 ("heading_nees_mean", "heading NEES mean", "{:.2f}")]


def coverage_rows(ev: Evaluation, raw: bool = False) -> list[dict]:
    """One row per (video, method with a covariance), then the pooled rows: the
    :class:`~carttrack.uncertainty.CoverageStats` fields (``raw``: before the covariance
    calibration) and whether the covariance was calibrated."""
    rows = []
    for video in ev.videos + [None]:
        for m in ev.methods:
            c = ev.coverage(m, video, raw)
            if c is not None:
                rows.append({"video": "all" if video is None else str(video), "method": m,
                             "calibrated": ev.calibrated_covariance(m) and not raw, **asdict(c)})
    return rows


def coverage_markdown(ev: Evaluation, raw: bool = False) -> str:
    """The coverage table (nominal: 68 % / 95 %, NEES mean 2 for the position and 1 for the heading)."""
    rows = coverage_rows(ev, raw)
    if not rows:
        return "(no method with a covariance)\n"
    head = ["video", "method", "frames"] + [c[1] for c in COVERAGE_COLS]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        vals = [row["video"], row["method"] + (" (calibrated)" if row["calibrated"] else ""), str(row["frames"])]
        vals += [fmt.format(row[key]).replace("%", " %") for key, _, fmt in COVERAGE_COLS]
        out.append("| " + " | ".join(vals) + " |")
    return "\n".join(out) + "\n"


def coverage_csv_text(ev: Evaluation) -> str:
    """Coverage rows after (``stage`` calibrated, or the tracker's own where nothing was
    calibrated) and before (``stage`` raw) the covariance calibration."""
    rows = [{"stage": "calibrated" if r["calibrated"] else "tracker", **r} for r in coverage_rows(ev)]
    rows += [{"stage": "raw", **r} for r in coverage_rows(ev, raw=True) if ev.calibrated_covariance(r["method"])]
    if not rows:
        return ""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def plot_coverage_reliability(ev: Evaluation, out_path: Path, raw: bool = True) -> Path | None:
    """reliability.png: expected against observed coverage, position and heading, every
    method with a covariance (pooled frames); dashed: before the calibration."""
    from .uncertainty import reliability
    curves = {}
    for m in ev.methods:
        n = ev.nees(m)
        if n is None:
            continue
        curves[m] = reliability(n)
        if raw and ev.calibrated_covariance(m):
            curves[m + " (raw)"] = reliability(ev.nees(m, raw=True))
    if not curves:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .plot import plot_reliability, save_figure
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, what in zip(axes, ("position", "heading")):
        plot_reliability(ax, {m: c[what] for m, c in curves.items()})
        ax.set_title(f"{what}: {'ellipses' if what == 'position' else 'intervals'}, all folds pooled")
    path = save_figure(fig, out_path)
    plt.close(fig)
    return path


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
    if coverage_rows(ev):
        md += ("\n## Uncertainty: coverage of the position ellipses and heading intervals (nominal 68 % / 95 %; "
               "NEES mean nominal 2 for the position, 1 for the heading)\n\n" + coverage_markdown(ev))
        if any(ev.calibrated_covariance(m) for m in ev.methods):
            md += "\nBefore the covariance calibration (the trackers' own covariance):\n\n" + coverage_markdown(ev, True)
    md += "\n## Table II of the paper next to ours\n\n" + paper_table_ii_markdown(ev)
    md += "\n## Table I: lower bound (optimal nearest neighbour, Eq. 1)\n\n" + lower_bound_markdown(ev)
    paths["markdown"] = atomic_write_text(out_dir / "evaluate.md", md)
    paths["csv"] = atomic_write_text(out_dir / "evaluate.csv", csv_text(ev, baseline))
    cov_csv = coverage_csv_text(ev)
    if cov_csv:
        paths["coverage_csv"] = atomic_write_text(out_dir / "coverage.csv", cov_csv)
    if plots:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from .plot import ELLIPSES_EVERY, plot_error_tradeoff, plot_trajectory, save_figure
        fig, ax = plt.subplots(figsize=(6, 4.5))
        pts = {m: (ev.stats(m).pos_mean_m, ev.stats(m).ori_mean_deg) for m in ev.methods}
        plot_error_tradeoff(ax, pts, lower_bound_rows(ev.lower_bound))
        ax.set_title("EgoCart leave-one-video-out (all labelled videos)")
        paths["fig5"] = save_figure(fig, out_dir / "fig5.png")
        plt.close(fig)
        rel = plot_coverage_reliability(ev, out_dir / "reliability.png")
        if rel is not None:
            paths["reliability"] = rel
        for v in ev.videos:
            ms = ev.methods
            fig, axes = plt.subplots(len(ms), 1, figsize=(9, 4.2 * len(ms)), squeeze=False)
            for ax, m in zip(axes[:, 0], ms):
                r = ev.get(m, v)
                plot_trajectory(ax, r.trajectory, ev.gt_pos_m[v], ev.ref_pos_m[v], ellipses_every=ELLIPSES_EVERY)
                ax.set_title(f"video {v}: {m} (mean pos err {r.pe.mean():.2f} m, max {r.pe.max():.1f} m)")
            paths[f"traj_{v}"] = save_figure(fig, out_dir / f"trajectories_video{v}.png")
            plt.close(fig)
    return paths
