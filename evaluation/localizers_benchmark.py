"""Leave-one-video-out benchmark of every localizer on EgoCart.

    nice python evaluation/localizers_benchmark.py --data /work/shared/egocart \
        [--localizers cnn,triplet,...] [--out evaluation/results_localizers.md]

For each localizer and each labelled video: fit on the other labelled videos, localize
the video frame by frame (1-NN rows: rank-0 candidate; "+TC": the paper's temporal
constraint, ``localize_tc``; regression rows: the per-frame regression). Reports
per-video and overall (pooled over every frame) errors, model size, index memory,
time per frame and the CPU time of every training, and writes a markdown report.

Per-fold Measurements are cached under ``CACHE/measurements``
(:class:`carttrack.protocol.FoldLocalizer` with ``persist=True``), so trackers can be fed
from them without refitting (``evaluation/trackers_on_localizers.py``).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from carttrack import paper
from carttrack.benchmarking import command, machine, now
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import Dataset, Video, load_dataset
from carttrack.localizers.registry import LOCALIZER_NAMES, REGRESSION_NAMES
from carttrack.metrics import ErrorStats, frame_errors
from carttrack.paper import PAPER_NAMES, PAPER_TABLE_II
from carttrack.protocol import FoldLocalizer, lovo_folds

log = logging.getLogger("localizers_benchmark")
HERE = Path(__file__).resolve().parent


def mode_of(name: str, how: str) -> str:
    """The row of a search: ``reg`` (a regressor's regression), ``nn`` or ``tc``."""
    return "reg" if name in REGRESSION_NAMES else how


# --- timing of the per-frame features ------------------------------------------------

def feature_ms_per_frame(name: str, video: Video, n: int = 32, repeats: int = 3) -> dict:
    """CPU and wall ms per frame to compute the localizer's input feature from the JPEG:
    the fastest of ``repeats`` runs over ``n`` frames (the machine is shared; the
    fastest run is the least disturbed one), with the slowest run for reference."""
    if name == "fisher":
        from carttrack.localizers.fisher import DenseSift
        ex, what = DenseSift(), "dense SIFT (OpenCV)"
    else:
        from carttrack.features import EfficientNetLite0
        ex = EfficientNetLite0()
        what = f"EfficientNet-Lite0 forward ({ex.backend}, batch {ex.batch_size})"
    paths = video.image_paths[:n]
    ex.extract(paths[:4])  # warm-up (loads the model)
    runs = []
    for _ in range(repeats):
        t0, w0 = time.process_time(), time.time()
        ex.extract(paths)
        runs.append((1000 * (time.process_time() - t0) / len(paths), 1000 * (time.time() - w0) / len(paths)))
    runs.sort()
    return {"cpu_ms": runs[0][0], "wall_ms": runs[0][1], "cpu_ms_slowest": runs[-1][0], "what": what,
            "n": len(paths), "repeats": repeats}


def backbone_nbytes() -> int:
    from carttrack.features import EfficientNetLite0
    m = EfficientNetLite0().model()
    return int(sum(p.numel() * p.element_size() for n, p in m.named_parameters() if not n.startswith("_fc")))


# --- report ---------------------------------------------------------------------

ROW_LABEL = {"nn": "1-NN", "tc": "1-NN + TC", "reg": "regression"}


def _mb(b) -> str:
    return f"{b / 2 ** 20:.1f} MiB" if b >= 2 ** 20 else f"{b / 2 ** 10:.0f} KiB"


NOTES = """## How each localizer is built (and what was decided where the issue is silent)

All fitting uses the fold's four reference videos only; every trained artifact is cached
under `CACHE/models/<kind>-<hash of every training parameter>/<hash of the reference
images+labels>` (atomic writes) and training is seeded (torch, numpy).

- **cnn**: the existing 1-NN baseline on frozen EfficientNet-Lite0 global descriptors
  (1280-D, average pooled, L2-normalised), cosine similarity.
- **fisher**: dense upright SIFT from OpenCV (`SIFT.compute` on a grid: every 6 px,
  keypoint size 4 = 4x4 bins of 6 px, i.e. 24-px patches; 819 descriptors per 256x144
  frame), RootSIFT, PCA to 80 dims, spatial enhancement by appending the keypoint's
  normalised image position (x/W - 0.5, y/H - 0.5) to the 80 PCA dims (82-D),
  256-component diagonal GMM (scikit-learn `GaussianMixture`, `covariance_type="diag"`,
  k-means++ init, at most 30 EM iterations), improved Fisher vector (gradients w.r.t.
  means and standard deviations, Fisher-information normalised, power 0.5, L2):
  41,984-D. PCA and GMM are fitted on 60,000 descriptors: 60 random descriptors from each
  of 1,000 reference frames taken at an even stride (a subsample: EM on all ~7M
  descriptors of a fold would take hours on 2 cores). The index stores the Fisher vectors
  as float16 (no PCA of the Fisher vectors). Step 6 instead of a finer grid, and 24-px
  patches, keep dense SIFT at ~11-15 ms/frame (OpenCV's `size=16` means a 96-px patch and
  costs ~115 ms/frame). Dense SIFT of the 10,259 labelled frames took 135 CPU s (once,
  cached as uint8, 1.0 GiB); the five folds (PCA + GMM, Fisher encoding of every frame, 1-NN
  and TC searches) then took 12-16 min of wall time, well inside the ~25 CPU-min budget, so
  no coarser grid was needed beyond the choices above.
- **triplet**: projection head on the frozen 1280-D descriptors: a linear 1280->256 map
  initialised to PCA whitening (singular values^-0.5) plus a residual MLP 1280->512->ReLU->256
  whose last layer starts at zero; output L2-normalised. (A plain randomly initialised
  1280->512->256 MLP was worse than the frozen baseline on the development split and is
  kept as `arch="mlp"`.) Pairs: positive = closer than 30 cm **and** heading within 45 deg;
  negative = every other pair. Anchors: reference frames with a positive in another
  reference video (cross-video matching is what LOVO asks); per anchor one random
  cross-video positive and 8 hard negatives sampled from its 50 most similar negatives in
  the frozen feature space (look-alike places, mined once) and in the current embedding
  (re-mined every epoch), plus 4 random negatives; loss = mean relu(0.2 + d(a,p) - d(a,n)).
  Adam lr 1e-4, weight decay 1e-4, batch 256, 5 epochs. `finetune_last_block=True`
  additionally fine-tunes EfficientNet-Lite0's last stage (block 15 + head conv, BN
  statistics frozen) on cached stage inputs; it is implemented and smoke-tested but not
  benchmarked (CPU budget).
- **posenet, the default since 2026-12-17** = the fine-tuned configuration below with
  `finetune_from=15, hidden=512, epochs=25, lr_schedule="cosine", betas=[62.5]`
  (`evaluation/results_posenet_cosine25.md`: PoseNet better than the 15-epoch constant-rate
  default of 2026-12-16 on all five folds). That one is `--option epochs=15 --option
  'lr_schedule="constant"'` (`posenet.FINETUNED_E15`; `evaluation/results_posenet_e15.md`: better
  than the frozen head on all five folds). The frozen head is `--option finetune_from=null
  --option hidden=1024 --option epochs=30 --option 'betas=[500,250,125,62.5]' --option
  'lr_schedule="constant"'` (`posenet.FROZEN_HEAD`, its cached models keep their keys).
- **posenet, frozen head** (the default before): EfficientNet-Lite0 frozen entirely (full fine-tuning of a CNN on 10k images
  x 5 folds x 4 betas is impossible on 2 cores); the trainable regression head works on
  the cached global 1280-D descriptors (not the 1280x4x8 pre-pool maps: that would need a
  second 14-minute backbone pass and ~1 GB of cache). Head: standardise -> 1280->1024 ->
  ReLU -> dropout 0.3 -> 4 (x, y in metres via the training mean/std; u, v raw), loss
  ||p - p^|| + beta ||q - q^||, Adam lr 1e-3, batch 64, up to 30 epochs. beta from
  {500, 250, 125, 62.5} and the epoch count are chosen on the validation video (the
  highest-id reference video, held out) by mean position error (m) + mean orientation
  error (deg) / 10; the final head is retrained on all four reference videos with that
  beta for that many epochs. (u, v) is renormalised at test time.
- **posenet, fine-tuned** (`finetune_from=15`, see `evaluation/results_posenet.md`; `lr_schedule`
  `constant` (default) or `cosine`, per epoch over `epochs`):
  EfficientNet-Lite0's last stage (block 15) and head conv are trained, BatchNorm statistics
  frozen and folded into the convolutions; everything below block 15 is frozen, run once per
  image on ONNX Runtime and cached (float16 (192, 4, 8) maps, plus `aug_variants` augmented
  variants: crop of side >= 85 % resized back, brightness/contrast/saturation x [0.8, 1.2],
  no flips; each epoch draws one variant per image). Spatial head on the (1280, 4, 8) maps:
  1x1 conv to 32 channels + ReLU, flattened (1024), dropout, FC `hidden` + ReLU (the internal
  features), dropout, FC 4. Same loss, beta/epoch selection on the validation video and
  final retrain as the frozen head; Adam lr 1e-3 (head) / 1e-4 (blocks), torch threads fixed,
  deterministic algorithms.
- **posenet-nn**: cosine 1-NN on PoseNet's penultimate activations (`hidden`-D: 512 by default, 1024 frozen head; after ReLU,
  L2-normalised) of the final head.
- **svr-triplet / svr-posenet**: four RBF `sklearn.svm.SVR` (x, y, u, v; standardised
  targets; tube 0.1 m for x, y and 0.05 for u, v), (u, v) renormalised. svr-posenet since
  2026-12-17 (`evaluation/results_svr_selection.md`, `select="validation"`): C in {0.3, 1, 3, 10, 30,
  100, 300} and gamma in {0.125, 0.25, 0.5, 1, 2, 4, 8} / (median squared feature distance)
  per target, each fitted on 3,000 frames drawn at random from the training videos (the
  validation feature model's features) and scored by MSE on every frame of the validation
  video, whose features come from a model that never saw it (as the test video's come from
  the final model). svr-triplet, and svr-posenet before (`select="cv"`, `svr.LEGACY_CV`; svr-triplet
  keeps it, `svr.ROW_DEFAULTS`: the validation selection was 0.03 m worse for it pooled): C in {1, 10, 100}, gamma in
  {0.125, 0.5, 2, 8}, grouped cross-validation (one fold per training video, MSE) on 1,500
  frames: its features come from a model that saw those videos, so the CV was optimistic
  and chose edges of its grid. Final SVRs on every reference frame with the final feature
  model.
- **Regression covariances** (K=1 measurements): a constant (3, 3) covariance of the
  residuals (dx, dy, dheading) on the held-out validation video, from a model trained
  without it (the residuals are stored with the model): by default (`cov_method="mcd"`)
  minimum covariance determinant on 90% support (the core of the error distribution; gross
  errors are left to the trackers' heavy-tailed model); `full` = the sample covariance;
  `decorrelated` = `full` x the residuals' integrated autocorrelation time (see
  `evaluation/results_posenet.md`).
- **Retrieval + TC**: `temporal_constraint` of carttrack.localizers.retrieval over each
  localizer's own index and query features (radius 4 m).
- Development choices (triplet head/lr/epochs, SVR grid) were made on a split inside
  fold 0's reference set (fit on videos 1, 2, 4, evaluate on 6); video 0 was not looked at.
"""


def run_benchmark(data: Path, names: list[str], cache_dir: Path, k: int, seed: int, out: Path | None,
                  command: str, progress: bool = False, videos: list[int] | None = None,
                  options: dict | None = None) -> dict:
    """``videos``: the test videos of the folds to run (default: every labelled video);
    ``options``: localizer options (e.g. ``finetune_from``) given to every localizer."""
    ds = load_dataset(data)
    folds = FoldLocalizer(cache_dir, k, seed, progress, persist=True, **(options or {}))
    results = {}
    feature_timing: dict[str, dict] = {}
    fresh = cached = 0
    for name in names:
        log.info("=== %s", name)
        per_mode: dict[str, dict] = {}
        infos = {}
        for test, refs in lovo_folds(ds, videos):
            print(f"[{time.strftime('%H:%M:%S')}] {name}: test video {test.video_id} "
                  f"(reference {[v.video_id for v in refs]})", flush=True)
            searched = folds.localize_all(name, test, refs)
            ms = {mode_of(name, how): f.measurements for how, f in searched.items()}
            info = next(iter(searched.values())).info
            infos[test.video_id] = info
            is_fresh = any(f.fresh for f in searched.values())
            fresh, cached = (fresh + 1, cached) if is_fresh else (fresh, cached + 1)
            for mode, m in ms.items():
                per_mode.setdefault(mode, {})[test.video_id] = frame_errors(m.best(), test)
            print(f"    train cpu {info.get('train_cpu_s', 0):.1f}s, fit cpu {info.get('fit_cpu_s', 0):.1f}s, "
                  + ", ".join(f"{mode}: pe_mean {np.mean(per_mode[mode][test.video_id][0]):.3f} m"
                              for mode in ms), flush=True)
        kind = "dsift" if name == "fisher" else "cnn"
        if kind not in feature_timing:  # measured once per feature type
            feature_timing[kind] = feature_ms_per_frame(name, ds.video(ds.labelled_ids[0]))
        results[name] = {"errors": per_mode, "info": infos, "feature": feature_timing[kind]}
    print(f"folds localized now: {fresh}, reused from the measurement cache: {cached}")
    report = render(results, ds, command, cache_dir, k, seed, (fresh, cached))
    if out is not None:
        atomic_write_text(out, report)
        print(f"wrote {out}")
    return results


def _stats_rows(errs: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict:
    rows = {vid: ErrorStats.from_errors(pe, oe) for vid, (pe, oe) in sorted(errs.items())}
    pe = np.concatenate([e[0] for e in errs.values()])
    oe = np.concatenate([e[1] for e in errs.values()])
    rows["all"] = ErrorStats.from_errors(pe, oe)
    return rows


def _fmt_stats(s: ErrorStats) -> str:
    return (f"{s.pos_mean_m:.2f} | {s.pos_median_m:.2f} | {s.ori_mean_deg:.1f} | {s.ori_median_deg:.1f} | "
            f"{s.pos_p95_m:.2f} | {s.pos_max_m:.1f} | {100 * s.frac_pos_over_2m:.1f}")


def _fold_wall_min(results: dict) -> float:
    tot = 0.0
    for r in results.values():
        for info in r["info"].values():
            tot += info.get("fit_wall_s", 0.0) + sum(info.get(f"{m}_wall_s", 0.0) for m in ("nn", "tc", "reg"))
    return tot / 60.0


def render(results: dict, ds: Dataset, command: str, cache_dir: Path, k: int, seed: int,
           folds: tuple[int, int] = (0, 0)) -> str:
    bb = backbone_nbytes() if any(n != "fisher" for n in results) else 0
    L = ["# Localizers: leave-one-video-out on EgoCart", "",
         f"- command: `{command}`",
         f"- machine: {machine()}; load average {os.getloadavg()[0]:.1f} when the report was written (the 2 cores "
         "may be shared with other jobs: see the load)",
         f"- date: {now()}",
         f"- data: {ds.root} - labelled videos {ds.labelled_ids} "
         f"({', '.join(f'{v}: {len(ds.video(v))}' for v in ds.labelled_ids)} frames); each video localized "
         "against the other four; nothing of the test video is used for fitting",
         f"- k = {k} candidates per frame (errors use rank 0), seed = {seed}; cache: `{cache_dir}`; "
         f"folds localized by this invocation: {folds[0]}, reused from the measurement cache: {folds[1]} "
         "(training CPU times are those recorded when each model was trained); recorded wall time of "
         f"the fold work (fit + localize, summed over localizers and folds): {_fold_wall_min(results):.0f} min",
         "- errors: pe = position error (m), oe = orientation error (deg); p95/max of pe; >2 m = % of frames "
         "with pe > 2 m. 'all' pools every frame of the five folds.", ""]
    tested = sorted({v for r in results.values() for errs in r["errors"].values() for v in errs})
    n_tested = sum(len(ds.video(v)) for v in tested)
    L += [f"## Overall (all {n_tested:,} labelled frames pooled)" if tested == list(ds.labelled_ids)
          else f"## Overall (the {n_tested:,} frames of test videos {', '.join(map(str, tested))} pooled: "
          "not every fold)", "",
          "| localizer | row | pe_mean | pe_median | oe_mean | oe_median | p95 | max | >2 m % | paper Table II (mean) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    ours = {}
    for name, r in results.items():
        for mode, errs in r["errors"].items():
            s = _stats_rows(errs)["all"]
            method = f"{name}+tc" if mode == "tc" else name
            ours[method] = s
            L.append(f"| {PAPER_NAMES.get(name, name)} | {ROW_LABEL[mode]} | {_fmt_stats(s)} | "
                     f"{PAPER_TABLE_II.get(method, 'not in the paper')} |")
    L += ["", "## Table II of the paper next to ours", "", paper.SPLIT_NOTE, "", paper.table_ii_markdown(ours)]
    L += ["## Per video", "", "| localizer | row | video | frames | pe_mean | pe_median | oe_mean | oe_median | p95 | "
          "max | >2 m % |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        for mode, errs in r["errors"].items():
            for vid, s in _stats_rows(errs).items():
                L.append(f"| {name} | {ROW_LABEL[mode]} | {vid} | {s.frames} | {_fmt_stats(s)} |")
    L += ["", "## Cost", "",
          "Training CPU time is process CPU seconds (all threads) of each fold's training on the 2-core "
          "machine, as recorded when the model was first trained (models are cached and reused). "
          "Time per frame = feature (from the JPEG) + prediction (the localizer on cached features: "
          "projection/encoding + search or regression), CPU ms, measured on this shared machine. "
          "posenet's training covers the four beta runs on the validation split plus the final retrain; "
          "posenet-nn reuses that model (no training of its own); svr-* training includes its feature "
          "model (svr-triplet: the final and the validation-split triplet embeddings; svr-posenet: the whole "
          "PoseNet fit, shared with posenet) plus the grid search and the two SVR fits. fisher's training is "
          "PCA + GMM; encoding the reference Fisher vectors is part of its fit, not counted here. "
          "Model sizes count float32 parameters (SVR: support vectors + dual coefficients); "
          "index memory = reference descriptors + poses.", "",
          "| localizer | row | training CPU s per fold (videos 0,1,2,4,6) | total training CPU s | model size | "
          "index memory (per fold, mean) | feature ms/frame | prediction ms/frame | total ms/frame |",
          "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        infos = r["info"]
        tr = [infos[v].get("train_cpu_s", 0.0) for v in sorted(infos)]
        msize = np.mean([infos[v].get("model_nbytes", 0) for v in infos])
        isize = np.mean([infos[v].get("index_nbytes", 0) for v in infos])
        if name == "fisher":
            model = f"{_mb(msize)} (PCA + GMM)"
        elif name == "cnn":
            model = f"{_mb(bb)} (EfficientNet-Lite0 backbone, frozen)"
        else:
            model = f"{_mb(msize)} + {_mb(bb)} frozen backbone"
        for mode in r["errors"]:
            n = sum(infos[v]["n_test"] for v in infos)
            pred = 1000 * sum(infos[v].get(f"{mode}_cpu_s", np.nan) for v in infos) / n
            feat = r["feature"]["cpu_ms"]
            L.append(f"| {name} | {ROW_LABEL[mode]} | {', '.join(f'{t:.0f}' for t in tr)} | {sum(tr):.0f} | {model} | "
                     f"{_mb(isize) if isize else '-'} | {feat:.1f} | {pred:.2f} | {feat + pred:.1f} |")
    feats = {r["feature"]["what"]: r["feature"] for r in results.values()}
    L += ["", "Feature timing (once per feature type, single process, fastest of "
          f"{next(iter(feats.values()))['repeats']} runs; the machine is shared): " + "; ".join(
              f"{what}: {f['cpu_ms']:.1f} CPU ms / {f['wall_ms']:.1f} wall ms per frame over {f['n']} frames "
              f"(slowest run {f['cpu_ms_slowest']:.1f} CPU ms)" for what, f in feats.items()), ""]
    sel = []
    for name, r in results.items():
        for v, info in sorted(r["info"].items()):
            if "selection" in info:
                s = info["selection"]
                wall = f", training wall {s['train_wall_s'] / 60:.1f} min" if "train_wall_s" in s else ""
                sel.append(f"| {name} | {v} | beta={s['beta']:g}, epochs={s['best_epoch']}, "
                           f"validation video {s['val_video']}{wall} |")
            if "report" in info:
                rep = info["report"]
                sel.append(f"| {name} | {v} | " + ", ".join(
                    f"{t}: C={rep[t]['C']:g}, gamma={rep[t]['gamma']:g}"
                    + (f" (edge: {', '.join(rep[t]['edge'])})" if rep[t].get("edge") else "") for t in ("x", "y", "u", "v"))
                    + f" (gamma unit {rep['gamma_unit']:.3g}; selected by "
                    + ("validation-video MSE" if rep.get("select") == "validation" else "grouped CV")
                    + (f", {rep['select_cpu_s']:.0f} CPU s" if "select_cpu_s" in rep else "") + ") |")
            if "cov" in info:
                c = np.asarray(info["cov"])
                sel.append(f"| {name} | {v} | calibrated sigma x={np.sqrt(c[0, 0]):.2f} m, y={np.sqrt(c[1, 1]):.2f} m, "
                           f"heading={np.degrees(np.sqrt(c[2, 2])):.1f} deg |")
    if sel:
        L += ["## Selected hyper-parameters and calibrated covariances (per test video)", "",
              "| localizer | test video | selection |", "|---|---|---|"] + sel + [""]
    L += [NOTES]
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="EgoCart-style dataset folder (default: $CARTTRACK_DATA)")
    ap.add_argument("--localizers", default=",".join(LOCALIZER_NAMES),
                    help=f"comma-separated, from {', '.join(LOCALIZER_NAMES)}")
    ap.add_argument("--cache", type=Path, default=None, help="cache folder (default: $CARTTRACK_CACHE or the "
                    "user cache)")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "results_localizers.md")
    ap.add_argument("--videos", default=None, help="comma-separated test videos of the folds to run "
                    "(default: every labelled video)")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="localizer option for every localizer of this run (VALUE is JSON, e.g. "
                    "finetune_from=15, betas=[125,62.5]); repeatable")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    names = [n.strip() for n in a.localizers.split(",") if n.strip()]
    bad = [n for n in names if n not in LOCALIZER_NAMES]
    if bad:
        ap.error(f"unknown localizer(s) {', '.join(bad)}; choose from {', '.join(LOCALIZER_NAMES)}")
    options = {}
    for opt in a.option:
        key, sep, val = opt.partition("=")
        if not sep or not key:
            ap.error(f"--option {opt!r}: expected KEY=VALUE")
        try:
            options[key] = json.loads(val)
        except json.JSONDecodeError:
            ap.error(f"--option {opt!r}: VALUE is not JSON")
    videos = None
    if a.videos:
        try:
            videos = [int(v) for v in a.videos.split(",") if v.strip()]
        except ValueError:
            ap.error(f"--videos {a.videos!r}: expected comma-separated video ids")
    cache = a.cache or default_cache_dir()
    if a.data is None:
        import os
        from carttrack.benchmarking import DATA_ENV
        if not os.environ.get(DATA_ENV):
            ap.error(f"no dataset: give --data DIR or set {DATA_ENV}")
        a.data = Path(os.environ[DATA_ENV])
    run_benchmark(a.data, names, cache, a.k, a.seed, a.out, command("localizers_benchmark.py", argv), a.progress,
                  videos, options)
    return 0


if __name__ == "__main__":
    sys.exit(main())
