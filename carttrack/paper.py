"""The EgoCart paper's published tables (Spera et al., ICPR 2018), for the reports to put
beside ours. Copied from ``../shared/egocart/PAPER.md``.

They are on the paper's own split (train: videos 0, 1, 2, 4, 6, 8; test: videos 3, 5, 7),
while carttrack reports leave-one-video-out over the labelled videos 0, 1, 2, 4, 6 (four
reference videos per fold instead of six): compare shapes and ranks, not digits.
Position errors in metres, orientation errors in degrees.
"""
from __future__ import annotations

SPLIT_NOTE = ("The paper's numbers are on its own split of EgoCart (train videos 0, 1, 2, 4, 6, 8; test videos "
              "3, 5, 7); ours are leave-one-video-out over the labelled videos of this dataset (on EgoCart 0, 1, "
              "2, 4, 6: four reference videos per fold, not six): compare shapes and ranks, not digits.")

# Table I: alpha -> (mean P.E. m, mean O.E. deg, median P.E. m, median O.E. deg);
# d = alpha * d_p[m] + (1 - alpha) * d_o[rad]
TABLE_I = {
    0.0: (9.89, 0.54, 9.00, 0.31),
    0.1: (0.32, 1.73, 0.27, 1.34),
    0.2: (0.25, 2.48, 0.21, 1.87),
    0.3: (0.21, 3.20, 0.18, 2.35),
    0.4: (0.18, 4.03, 0.16, 2.84),
    0.5: (0.16, 4.99, 0.14, 3.44),
    0.6: (0.14, 6.31, 0.12, 4.22),
    0.7: (0.12, 7.98, 0.11, 5.28),
    0.8: (0.11, 10.47, 0.10, 6.63),
    0.9: (0.09, 17.31, 0.08, 10.08),
    1.0: (0.05, 90.45, 0.04, 90.47),
}

# Table II: method -> (mean P.E. m, mean O.E. deg, median P.E. m, median O.E. deg), with the
# carttrack method that stands in for it (VGG16 fc7 -> EfficientNet-Lite0: "cnn").
TABLE_II = {
    "1-NN FISHER": ("fisher", (1.63, 13.48, 0.31, 3.32)),
    "1-NN VGG16": ("cnn", (0.72, 7.32, 0.28, 3.11)),
    "1-NN TRIPLET": ("triplet", (0.55, 6.52, 0.28, 3.17)),
    "1-NN POSENET": ("posenet-nn", (2.17, 11.53, 1.38, 7.07)),
    "1-NN TRIPLET TC": ("triplet+tc", (0.44, 5.76, 0.29, 3.20)),
    "1-NN VGG16 TC": ("cnn+tc", (0.52, 7.09, 0.28, 3.13)),
    "POSENET": ("posenet", (1.62, 7.52, 1.23, 4.63)),
    "SVR POSENET": ("svr-posenet", (1.96, 10.10, 1.54, 6.14)),
    "SVR TRIPLET": ("svr-triplet", (1.46, 8.04, 0.90, 4.39)),
}


def table_i_markdown(ours=None) -> str:
    """The paper's Table I; with ``ours`` (rows of :func:`carttrack.metrics.lower_bound_rows`)
    our numbers beside it, alpha by alpha."""
    mine = {round(r.alpha, 1): r for r in (ours or [])}
    head = ["alpha", "paper mean pos (m)", "paper mean ori (deg)", "paper median pos (m)", "paper median ori (deg)"]
    if mine:
        head += ["ours mean pos (m)", "ours mean ori (deg)", "ours median pos (m)", "ours median ori (deg)"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for a, (mp, mo, dp, do) in TABLE_I.items():
        row = [f"{a:.1f}", f"{mp:.2f}", f"{mo:.2f}", f"{dp:.2f}", f"{do:.2f}"]
        if mine:
            r = mine.get(round(a, 1))
            row += (["-"] * 4 if r is None else [f"{r.mean_pos_err_m:.3f}", f"{r.mean_ori_err_deg:.2f}",
                                                 f"{r.median_pos_err_m:.3f}", f"{r.median_ori_err_deg:.2f}"])
        out.append("| " + " | ".join(row) + " |")
    return "\n".join(out) + "\n"


def table_ii_markdown(ours: dict | None = None) -> str:
    """The paper's Table II; ``ours`` maps a carttrack method name (``cnn``, ``cnn+tc``, ...)
    to its pooled :class:`~carttrack.metrics.ErrorStats`, shown beside it."""
    ours = ours or {}
    head = ["paper method", "paper mean pos (m)", "paper mean ori (deg)", "paper median pos (m)",
            "paper median ori (deg)", "carttrack method", "ours mean pos (m)", "ours mean ori (deg)",
            "ours median pos (m)", "ours median ori (deg)"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, (ours_name, (mp, mo, dp, do)) in TABLE_II.items():
        s = ours.get(ours_name)
        row = [name, f"{mp:.2f}", f"{mo:.2f}", f"{dp:.2f}", f"{do:.2f}", ours_name]
        row += (["-"] * 4 if s is None else [f"{s.pos_mean_m:.3f}", f"{s.ori_mean_deg:.2f}", f"{s.pos_median_m:.3f}",
                                             f"{s.ori_median_deg:.2f}"])
        out.append("| " + " | ".join(row) + " |")
    return "\n".join(out) + "\n"


# carttrack localizer -> the paper's name for it (the localizer benchmark's rows)
PAPER_NAMES = {"cnn": "1-NN CNN (EfficientNet-Lite0 here; VGG16 in the paper)", "fisher": "1-NN FISHER",
               "triplet": "1-NN TRIPLET", "posenet": "POSENET", "posenet-nn": "1-NN POSENET",
               "svr-triplet": "SVR TRIPLET", "svr-posenet": "SVR POSENET"}
# Table II on the paper's own split: carttrack method name -> "P.E. m / O.E. deg" (means)
PAPER_TABLE_II: dict[str, str] = {ours: f"{v[0]:.2f} m / {v[1]:.2f} deg" for ours, v in TABLE_II.values()}
