#!/usr/bin/env python3
"""Which run-time feature can drive the position scale of the covariance calibration? (issue 15)

A study, not a library feature: for the default smoother, leave-one-video-out on EgoCart,
it records every fold's reference runs (the runs :func:`carttrack.uncertainty.fit_from_runs`
is given: each reference video tracked by a tracker built from the other reference videos)
and the query's raw trajectory with its measurements, and then compares, per fold:

* position scales by bins of one run-time feature (the calibration's own fit code,
  :func:`carttrack.uncertainty._fit_pos_bins`), the number of bins and the feature picked
  by leave-one-run-out **inside the reference runs** (the query is not used for the pick);
* a scale regressed on several features at once (scikit-learn's
  ``HistGradientBoostingRegressor`` on log NEES, then one factor fitted on the coverage);
* bounds that use the query's labels (so, not calibrations): for every video the range
  of one constant position scale (heading sigma) that meets both per-video targets, and
  the best any calibration shared across videos can do for the heading.

usage: python evaluation/uncertainty_features.py --data DIR [--no-verify --no-odometry]
       [--capture runs.pkl | --from runs.pkl] --out report.md
"""
from __future__ import annotations

import argparse
import pickle
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import carttrack.uncertainty as U
from carttrack.angles import angle_diff_rad
from carttrack.benchmarking import command, load, machine, now
from carttrack.cache import atomic_write_text, default_cache_dir

LEVELS = U.FIT_LEVELS
C95, C68 = U.chi2_ppf(0.95, 2), U.chi2_ppf(0.68, 2)
LOG_FEATURES = ("near", "top0", "sig", "cspread")   # distances (m): modelled on a log scale


# --- recording ------------------------------------------------------------------------

def _pack(traj, meas, video) -> dict:
    d = dict(names=traj.names, tpos=traj.pos_m, th=traj.heading_rad, cov=traj.cov, mpos=meas.pos_m,
             mh=meas.heading_rad, score=meas.score, valid=meas.valid)
    if video is not None:
        d.update(gpos=video.pos_m, gh=video.heading_rad, vid=video.video_id)
    return d


def capture(data: str, off: bool, cache_dir: Path) -> dict:
    """Every fold's reference runs and raw query run of the smoother. The fits' disk cache is
    bypassed (a cached fit would skip the reference runs); the calibration is the default's."""
    from carttrack.data import load_dataset
    from carttrack.protocol import evaluate_lovo
    rec: dict = {"folds": [], "mode": "off" if off else "on"}
    fit_runs, calibrate, fit_cc = U.fit_from_runs, U.calibrate_trajectory, U.fit_covariance_calibration

    def rec_fit_runs(runs, levels=LEVELS):
        rec["folds"][-1]["refs"] = [_pack(t, m, v) for t, v, m in runs]
        return fit_runs(runs, levels)

    def rec_calibrate(tracker, context, traj, cache=None, meas=None):
        rec["folds"].append({"query": _pack(traj, meas, None)})
        return calibrate(tracker, context, traj, cache, meas)

    U.fit_from_runs, U.calibrate_trajectory = rec_fit_runs, rec_calibrate
    U.fit_covariance_calibration = lambda tracker, context, cache=None, levels=LEVELS: fit_cc(tracker, context, None,
                                                                                            levels)
    try:
        ds = load_dataset(data)
        ev = evaluate_lovo(ds, ["cnn"], ["smoother"], 10, cache_dir, 0, None, calibrate_covariance=True,
                           verify=False if off else None, odometry=not off)
    finally:
        U.fit_from_runs, U.calibrate_trajectory, U.fit_covariance_calibration = fit_runs, calibrate, fit_cc
    for f, v in zip(rec["folds"], ev.videos):
        vid = ds.video(v)
        f["query"].update(gpos=vid.pos_m, gh=vid.heading_rad, vid=v)
    return rec


# --- features -------------------------------------------------------------------------

def _window(x: np.ndarray, w: int, how) -> np.ndarray:
    p = np.concatenate([np.full(w, x[0]), x, np.full(w, x[-1])])
    return how(np.lib.stride_tricks.sliding_window_view(p, 2 * w + 1), axis=1)


def features(r: dict) -> dict[str, np.ndarray]:
    """Per-frame run-time features of one run (nothing here reads the labels). Larger
    values should mean less trust; ``ns*`` are the top-1 retrieval similarity, negated."""
    tp, mp, v, s = r["tpos"], r["mpos"], r["valid"], r["score"]
    d = np.linalg.norm(mp - tp[:, None], axis=2)
    near = np.where(v, d, np.inf).min(1)
    mean_c = np.nanmean(np.where(v[..., None], mp, np.nan), 1)
    f = {"near3": _window(near, 3, np.median),                      # the calibration's disagreement
         "near15": _window(near, 15, np.median),
         "top0_15": _window(d[:, 0], 15, np.median),                # distance to the top-1 candidate
         "cspread3": _window(np.sqrt(np.nanmean(np.where(v, np.sum((mp - mean_c[:, None]) ** 2, 2), np.nan), 1)),
                             3, np.median),                        # the candidates' own spread
         "frac1m_15": 1 - _window(np.nanmean(np.where(v, d < 1.0, np.nan), 1), 15, np.mean),
         "gap": -_window(s[:, 0] - np.where(v[:, 1], s[:, 1], s[:, 0] - 1), 3, np.median),
         "sig": np.sqrt(np.trace(r["cov"][:, :2, :2], axis1=1, axis2=2))}
    for w in (15, 30, 60):
        f[f"ns{w}"] = -_window(s[:, 0], w, np.mean)
    return f


class Runs:
    """Pooled frames of some runs: errors in each frame's covariance eigenbasis, features."""

    def __init__(self, runs: list[dict], floor_m: float | None = None):
        e = [r["tpos"] - r["gpos"] for r in runs]
        self.run = np.concatenate([np.full(len(x), i) for i, x in enumerate(e)])
        cov = np.concatenate([r["cov"][:, :2, :2] for r in runs])
        self.lam, vec = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
        self.lam = np.maximum(self.lam, 0.0)
        pe = np.concatenate(e)
        self.ej2 = np.einsum("nij,ni->nj", vec, pe) ** 2
        self.pe, self.cov = pe, cov
        fs = [features(r) for r in runs]
        self.f = {k: np.concatenate([x[k] for x in fs]) for k in fs[0]}
        if floor_m is None:   # the calibration's floor: RMS of the runs' median errors
            off = np.array([np.median(x, 0) for x in e])
            floor_m = float(np.sqrt(np.mean(np.sum(off ** 2, 1)) / 2))
        self.floor = floor_m

    def strided(self, n_max: int = U.MAX_FIT_FRAMES) -> "Runs":
        """The frames a fit uses (evenly strided to ``n_max``, as :func:`carttrack.uncertainty.fit_from_errors`)."""
        if len(self.run) <= n_max:
            return self
        i = np.linspace(0, len(self.run) - 1, n_max).round().astype(int)
        out = object.__new__(Runs)
        out.run, out.lam, out.ej2, out.pe, out.cov = self.run[i], self.lam[i], self.ej2[i], self.pe[i], self.cov[i]
        out.f, out.floor = {k: v[i] for k, v in self.f.items()}, self.floor
        return out

    def nees(self, k: np.ndarray, m=slice(None)) -> np.ndarray:
        return np.sum(self.ej2[m] / (k[:, None] * self.lam[m] + self.floor ** 2), 1)

    def sample(self, fname: str) -> U.ErrorSample:
        n = len(self.run)
        return U.ErrorSample(self.pe, self.cov, np.zeros(n), np.ones(n), self.run, self.f[fname])


def fit_bins(s: Runs, m: np.ndarray, fname: str, nb: int):
    """A predictor k(frames) from bins of one feature fitted on frames ``m`` (None: a bin too small)."""
    fit = U._fit_pos_bins(s.sample(fname).subset(m), nb, s.floor, LEVELS)
    if fit is None:
        return None
    edges, scales = np.asarray(fit[0]), np.asarray(fit[1])
    return lambda t: scales[np.searchsorted(edges, t.f[fname], "left")]


GBM_FEATURES = ("ns30", "near3", "top0_15", "sig", "frac1m_15", "gap", "cspread3")


def _x(s: Runs, names) -> np.ndarray:
    return np.stack([np.log(s.f[f] + 0.05) if f.startswith(LOG_FEATURES) else s.f[f] for f in names], 1)


def fit_gbm(s: Runs, m: np.ndarray, names=GBM_FEATURES, seed: int = 0):
    """k = c exp(g(features)), g regressed on log NEES of the raw covariance (for a right
    covariance up to a factor, E[log NEES | features] = log k + const), c on the coverage."""
    from sklearn.ensemble import HistGradientBoostingRegressor
    x = _x(s, names)[m]
    g = HistGradientBoostingRegressor(max_depth=2, max_iter=60, learning_rate=0.1, min_samples_leaf=300,
                                      random_state=seed).fit(x, np.log(s.nees(np.ones(int(m.sum())), m) + 1e-3))
    base = np.exp(g.predict(x))
    grid = np.asarray(U.POS_SCALE_GRID)
    xx = np.sum(s.ej2[m][None] / (grid[:, None, None] * base[None, :, None] * s.lam[m][None] + s.floor ** 2), 2)
    cov = np.stack([np.mean(xx <= U.chi2_ppf(a, 2), 1) for a in LEVELS], 1)
    c = grid[int(np.argmin(np.sum((cov - np.asarray(LEVELS)) ** 2, 1) + 1e-6 * np.abs(np.log(grid))))]
    return lambda t: c * np.exp(g.predict(_x(t, names)))


def loss(n: np.ndarray) -> float:
    return float(sum((np.mean(n <= U.chi2_ppf(a, 2)) - a) ** 2 for a in LEVELS))


def inner_loss(s: Runs, fitter) -> float:
    """Leave-one-run-out inside the reference runs: fit on the others, coverage loss on it, summed."""
    total = 0.0
    for r in np.unique(s.run):
        p = fitter(s, s.run != r)
        if p is None:
            return np.inf
        m = s.run == r
        total += loss(s.nees(p(s)[m], m))
    return total


def cover(n: np.ndarray) -> str:
    return f"{100 * np.mean(n <= C95):.1f} / {100 * np.mean(n <= C68):.1f}"


def in_range(n: np.ndarray) -> tuple[bool, bool]:
    return 0.90 <= np.mean(n <= C95) <= 0.98, 0.60 <= np.mean(n <= C68) <= 0.76


# --- the report -----------------------------------------------------------------------

BIN_FEATURES = ("near3", "near15", "top0_15", "cspread3", "frac1m_15", "gap", "sig", "ns15", "ns30", "ns60")
PICK_SETS = {"disagreement only (the default)": ("near3",),
             "retrieval similarity only (+-15/30/60 frames)": ("ns15", "ns30", "ns60"),
             "both": ("near3", "ns15", "ns30", "ns60")}


def study(rec: dict) -> str:
    folds = []
    for f in rec["folds"]:
        s = Runs(f["refs"])   # the floor from every frame, the fits on the strided frames (as the calibration)
        folds.append((f["query"]["vid"], s.strided(), Runs([f["query"]], s.floor)))
    out = ["### Position: one feature, bins picked per fold by leave-one-run-out inside the reference runs\n",
           "Inner loss: summed over the reference runs left out in turn, then over the five folds (the pick of each "
           "fold's number of bins, 1-5, uses its own inner loss only). The query columns use the query's labels: "
           "they were looked at.\n",
           "| feature | inner loss (sum of 5 folds) | " + " | ".join(f"video {v}: 95 % / 68 %" for v, _, _ in folds)
           + " | videos in both ranges |", "|---" * (len(folds) + 3) + "|"]
    inner: dict = {}
    for fn in BIN_FEATURES:
        tot, cells, ok = 0.0, [], 0
        for v, s, q in folds:
            losses = {nb: inner_loss(s, lambda t, m, nb=nb: fit_bins(t, m, fn, nb)) for nb in range(1, 6)}
            nb = min(losses, key=lambda k: (losses[k], k))
            inner[(v, fn)] = (losses[nb], nb)
            tot += losses[nb]
            n = q.nees(fit_bins(s, np.ones(len(s.run), bool), fn, nb)(q))
            ok += all(in_range(n))
            cells.append(f"{cover(n)} ({nb} bins)")
        out.append(f"| {fn} | {tot:.3f} | " + " | ".join(cells) + f" | {ok} |")
    out += ["\n### Position: the feature picked per fold too (among a set fixed before the pick)\n",
            "| features the fit may pick from | " + " | ".join(f"video {v}: picked, 95 % / 68 %" for v, _, _ in folds)
            + " | videos in both ranges |", "|---" * (len(folds) + 2) + "|"]
    for label, names in PICK_SETS.items():
        cells, ok = [], 0
        for v, s, q in folds:
            fn = min(names, key=lambda k: (inner[(v, k)][0], names.index(k)))
            nb = inner[(v, fn)][1]
            n = q.nees(fit_bins(s, np.ones(len(s.run), bool), fn, nb)(q))
            ok += all(in_range(n))
            cells.append(f"{fn} x{nb}: {cover(n)}")
        out.append(f"| {label} | " + " | ".join(cells) + f" | {ok} |")
    cells, tot, ok = [], 0.0, 0
    for v, s, q in folds:
        tot += inner_loss(s, fit_gbm)
        n = q.nees(fit_gbm(s, np.ones(len(s.run), bool))(q))
        ok += all(in_range(n))
        cells.append(cover(n))
    out += ["\n### Position: a scale regressed on several features (gradient boosting on log NEES)\n",
            f"features {', '.join(GBM_FEATURES)}; inner loss (5 folds) {tot:.3f}\n",
            "| " + " | ".join(f"video {v}: 95 % / 68 %" for v, _, _ in folds) + " | videos in both ranges |",
            "|---" * (len(folds) + 1) + "|", "| " + " | ".join(cells) + f" | {ok} |"]
    out += ["\n### Bound (uses the query's labels): one constant position scale per video\n",
            "The range of factors k on the raw covariance (with the fold's floor) that puts that video's 95 % "
            "coverage in [90, 98] and its 68 % in [60, 76]; q90/q76 of its raw NEES (a single factor can meet both "
            f"only if <= {C95 / C68:.2f}).\n", "| video | q90 / q76 | k meeting both | k with one shared factor "
            "(the default's one-scale fit) |", "|---|---|---|---|"]
    grid = np.exp(np.linspace(np.log(0.5), np.log(100.0), 400))
    for v, s, q in folds:
        n1 = q.nees(np.ones(len(q.run)))
        ks = [k for k in grid if all(in_range(q.nees(np.full(len(q.run), k))))]
        one = fit_bins(s, np.ones(len(s.run), bool), "near3", 1)(q)[0]
        out.append(f"| {v} | {np.quantile(n1, .9) / np.quantile(n1, .76):.2f} | "
                   f"{f'{ks[0]:.1f}-{ks[-1]:.1f}' if ks else 'none'} | {one:.2f} |")
    return "\n".join(out) + "\n"


def heading_study(rec: dict) -> str:
    q = [f["query"] for f in rec["folds"]]
    c95, c68 = U.chi2_ppf(0.95, 1), U.chi2_ppf(0.68, 1)
    out = ["### Heading: where the per-video offsets come from\n",
           "Median signed heading error of the track against the query's labels, of the top-1 candidate (a "
           "reference image's label) against the query's labels, and of the track against that candidate (deg).\n",
           "| video | track - labels | candidate 0 - labels | track - candidate 0 | robust spread of the error | "
           "median raw sigma |", "|---|---|---|---|---|---|"]
    e2, var = [], []
    for r in q:
        e = angle_diff_rad(r["th"], r["gh"])
        c = angle_diff_rad(r["mh"][:, 0], r["gh"])
        tc = angle_diff_rad(r["th"], r["mh"][:, 0])
        mad = 1.4826 * np.median(np.abs(e - np.median(e)))
        out.append(f"| {r['vid']} | {np.degrees(np.median(e)):+.2f} | {np.degrees(np.median(c)):+.2f} | "
                   f"{np.degrees(np.median(tc)):+.2f} | {np.degrees(mad):.2f} | "
                   f"{np.degrees(np.sqrt(np.median(r['cov'][:, 2, 2]))):.2f} |")
        e2.append(e * e)
        var.append(r["cov"][:, 2, 2])
    out += ["\n### Heading bound (uses the query's labels): one constant sigma per video\n",
            "| video | sigma for 95 % in [90, 98] (deg) | for 68 % in [60, 76] | both |", "|---|---|---|---|"]
    for r, e in zip(q, e2):
        a = np.sqrt(e)
        s95 = np.degrees(np.quantile(a, [.90, .98]) / np.sqrt(c95))
        s68 = np.degrees(np.quantile(a, [.60, .76]) / np.sqrt(c68))
        lo, hi = max(s95[0], s68[0]), min(s95[1], s68[1])
        out.append(f"| {r['vid']} | {s95[0]:.2f}-{s95[1]:.2f} | {s68[0]:.2f}-{s68[1]:.2f} | "
                   f"{f'{lo:.2f}-{hi:.2f}' if lo <= hi else 'none'} |")
    best, most = None, 0
    for a in np.exp(np.linspace(np.log(0.05), np.log(400.0), 120)):
        for b in np.radians(np.linspace(0.0, 6.0, 121)):
            c = [(np.mean(x / (a * v + b * b) <= c95), np.mean(x / (a * v + b * b) <= c68)) for x, v in zip(e2, var)]
            most = max(most, sum(.90 <= x <= .98 and .60 <= y <= .76 for x, y in c))
            band = sum(max(0, .90 - x, x - .98) ** 2 + max(0, .60 - y, y - .76) ** 2 for x, y in c)
            if best is None or band < best[0]:
                best = (band, a, b, c)
    out.append(f"\nAny calibration shared by the videos, `sigma'^2 = a sigma^2 + b^2` on a grid (a 0.05-400, b 0-6 deg): "
               f"at most {most} of {len(q)} videos meet both heading targets. Closest (least squared distance "
               f"outside the ranges): a = {best[1]:.2f}, b = {np.degrees(best[2]):.2f} deg, 95 % / 68 % per video "
               + ", ".join(f"{r['vid']}: {100 * x:.1f} / {100 * y:.1f}" for r, (x, y) in zip(q, best[3])) + ".\n")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="/work/shared/egocart")
    ap.add_argument("--no-verify", action="store_true", help="no geometric verification (on by default)")
    ap.add_argument("--no-odometry", action="store_true", help="no visual odometry (on by default)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--capture", type=Path, default=None, help="also keep the recorded runs in this pickle")
    g.add_argument("--from", dest="source", type=Path, default=None,
                   help="read recorded runs (of --capture) instead of tracking")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.source is not None and (args.no_verify or args.no_odometry):
        ap.error("--from reads runs recorded with their own settings: --no-verify/--no-odometry do not apply")
    if args.no_verify != args.no_odometry:
        ap.error("give both --no-verify and --no-odometry, or neither (the two cases of the uncertainty benchmark)")
    warnings.filterwarnings("ignore", category=RuntimeWarning)   # nanmean of frames with one valid candidate
    started, load0, t0 = now(), load(), time.perf_counter()
    if args.source is not None:
        with open(args.source, "rb") as fh:
            rec = pickle.load(fh)
        mode = f"runs read from {args.source}, recorded with verification and odometry {rec['mode']}"
    else:
        rec = capture(args.data, args.no_verify, args.cache or default_cache_dir())
        mode = "verification and odometry " + rec["mode"]
        if args.capture is not None:
            from carttrack.cache import atomic_write_bytes
            atomic_write_bytes(args.capture, pickle.dumps(rec))
    md = (f"- command: `{command('uncertainty_features.py', argv)}` ({mode})\n- machine: {machine()}\n"
          f"- date: {started}\n- load at the start: {load0}\n\n" + study(rec) + "\n" + heading_study(rec))
    md = md.replace("- load at the start", f"- wall time {time.perf_counter() - t0:.0f} s\n- load at the start")
    atomic_write_text(args.out, md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
