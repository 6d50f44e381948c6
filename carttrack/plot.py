"""Plots. Every function draws on a matplotlib ``ax`` it is given and returns it."""
from __future__ import annotations

import numpy as np

ELLIPSES_EVERY = 30  # trajectory plots of run and evaluate: the 95 % position ellipse of every n-th frame


def plot_store_map(ax, ref_pos_m, **kw):
    """The store's map: every reference position, as small grey dots."""
    style = {"s": 1, "c": "0.8", "label": "reference poses (map)", "zorder": 0}
    style.update(kw)
    ax.scatter(ref_pos_m[:, 0], ref_pos_m[:, 1], **style)
    return ax


def plot_trajectory(ax, traj, ground_truth_pos_m=None, ref_pos_m=None, ellipses_every: int = 0,
                    label: str = "estimate", color: str = "C1", ellipse_level: float = 0.95):
    """Estimated trajectory, ground truth where known, and the reference map.

    ``ellipses_every`` > 0 draws the ``ellipse_level`` (default 95 %) position ellipse
    (chi-square, 2 degrees of freedom) of every n-th frame when the trajectory has a
    covariance.
    """
    if ref_pos_m is not None:
        plot_store_map(ax, ref_pos_m)
    if ground_truth_pos_m is not None:
        ax.plot(ground_truth_pos_m[:, 0], ground_truth_pos_m[:, 1], "-", color="C0", lw=1.0, label="ground truth")
    ax.plot(traj.pos_m[:, 0], traj.pos_m[:, 1], "-", color=color, lw=0.8, alpha=0.9, label=label)
    if ellipses_every and traj.cov is not None:
        from matplotlib.patches import Ellipse
        from scipy.stats import chi2
        k = float(np.sqrt(chi2.ppf(ellipse_level, 2)))  # semi-axis = k * sqrt(eigenvalue)
        for i in range(0, len(traj), ellipses_every):
            c = traj.cov[i, :2, :2]
            w, v = np.linalg.eigh(c)
            w = np.sqrt(np.maximum(w, 0.0))
            ang = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
            ax.add_patch(Ellipse(traj.pos_m[i], 2 * k * w[1], 2 * k * w[0], angle=ang, fill=False, color=color,
                                 lw=0.5, alpha=0.6, label=f"{100 * ellipse_level:g} % ellipses" if i == 0 else None))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=7, markerscale=5)
    return ax


def plot_error_tradeoff(ax, methods: dict[str, tuple[float, float]], lower_bound_rows=None):
    """Paper Fig. 5: mean position error against mean orientation error per method,
    with the lower-bound curve of the optimal nearest neighbour (one point per alpha)."""
    if lower_bound_rows:
        pe = [r.mean_pos_err_m for r in lower_bound_rows]
        oe = [r.mean_ori_err_deg for r in lower_bound_rows]
        ax.plot(pe, oe, "k.--", lw=0.8, label="lower bound (optimal NN)")
        for r in lower_bound_rows:
            if r.alpha not in (0.0, 0.5, 0.9, 1.0):
                continue
            ax.annotate(f"α={r.alpha:g}", (r.mean_pos_err_m, r.mean_ori_err_deg), fontsize=6,
                        textcoords="offset points", xytext=(3, 3))
    for i, (name, (pe_m, oe_deg)) in enumerate(methods.items()):
        ax.plot([pe_m], [oe_deg], "o", color=f"C{i % 10}", label=name)
    ax.set_xlabel("mean position error (m)")
    ax.set_ylabel("mean orientation error (deg)")
    ax.set_xscale("symlog", linthresh=0.1)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7)
    return ax


def plot_reliability(ax, curves: dict):
    """Expected against observed coverage: ``curves`` maps a name to a list of
    (expected, observed) pairs (:func:`carttrack.uncertainty.reliability`); a name ending
    in ``(raw)`` is drawn dashed in the colour of the one before it."""
    ax.plot([0, 1], [0, 1], "k:", lw=0.8, label="calibrated (diagonal)")
    i = -1
    for name, pts in curves.items():
        raw = name.endswith("(raw)")
        if not raw:
            i += 1
        x, y = zip(*pts)
        ax.plot(x, y, "--" if raw else "-", marker=".", color=f"C{max(i, 0) % 10}", lw=1.0, label=name)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("expected coverage (nominal level)")
    ax.set_ylabel("observed coverage (share of frames)")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=6, loc="upper left")
    return ax


def save_figure(fig, path):
    """Save atomically (render to memory, then replace)."""
    import io
    from pathlib import Path

    from .cache import atomic_write_bytes
    buf = io.BytesIO()
    fmt = Path(path).suffix.lstrip(".") or "png"
    fig.savefig(buf, format=fmt, dpi=150, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())
