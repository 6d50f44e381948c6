#!/usr/bin/env python3
"""Speed and memory of carttrack on the real EgoCart data (issue 17), and the compact
reference index measured side by side with the exact one.

Sections (``--sections``, any subset, in this order):

* ``index``: every index variant (exact float32, float16, PCA + float16, faiss PQ and
  scalar quantization),
  leave-one-video-out over the labelled videos (cnn, no tracker): per-frame position
  error pooled and per video, bytes, fit and search time.
* ``index-tracker``: exact vs the default index with the tracker on top (same protocol).
* ``rescore``: 1-NN and the 4 m temporal constraint (leave-one-video-out) with the exact
  index, the default compact index, and the compact index re-scored exactly from the
  memory-mapped feature cache; error, time and memory.
* ``layout``: ONNX Runtime images/s for each (threads, batch size), and PyTorch's.
* ``int8``: the CNN float32 vs statically quantized to int8 (ONNX Runtime): images/s and
  CPU per image on the same frames, the descriptors' change, and leave-one-video-out
  accuracy of 1-NN and ``cnn+tracker`` on each precision.
* ``stages``: each stage's time per frame on the same frames of the query video, in one
  process: decode, CNN (PyTorch and ONNX Runtime side by side), retrieval (exact vs the
  default compact index), calibration pairs, tracker, writing. More stages: add a
  function to :data:`STAGES` with :func:`stage`.
* ``geometry``: SIFT per image, verification of K candidates per frame and visual odometry per
  frame pair, each with one BLAS thread (default) and threaded BLAS, interleaved rounds.
* ``run``: end to end ``carttrack run VIDEO`` (default 4: the video whose features are
  *not* cached, against cached reference features), ``--no-verify --no-odometry``, under ``/usr/bin/time -v``:
  frames/s and peak memory.
* ``run-all``: the same with everything ``run`` does by default (the query's SIFT and the
  verification of its candidates), the references' local features, camera and verified
  calibration pairs prepared in the cache first.
* ``first``: ``carttrack run VIDEO --cache EMPTY`` from an empty cache (model export,
  every reference and query feature, calibration, tracker): minutes and peak memory.

Each section writes ``evaluation/speed_artifacts/SECTION.md`` (with its own command,
machine and date) and ``results_speed.md`` is assembled from every section present,
so one section can be rerun alone.

usage: python evaluation/speed_benchmark.py [--data ../shared/egocart] [--sections index,layout,stages,run,first]
       [--video 4] [--tracker smoother] [--frames 512]
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from carttrack.benchmarking import DATA_ENV, machine
from carttrack.cache import atomic_write_text, default_cache_dir
from carttrack.data import load_dataset
from carttrack.features import EfficientNetLite0, FeatureStore, read_image_rgb
from carttrack.localizers.retrieval import DEFAULT_INDEX, build_index
from carttrack.metrics import ErrorStats, position_error_m
from carttrack.protocol import lovo_folds, reference_for

HERE = Path(__file__).resolve().parent

SECTIONS = ("index", "index-tracker", "rescore", "layout", "int8", "stages", "geometry", "run", "run-all", "first")
ARTIFACTS = HERE / "speed_artifacts"
INDEX_VARIANTS = ("exact", "f16", "pca128-f16", "pca256-f16", "pca384-f16", "pca512-f16", "pq64", "sq4", "sq6",
                  "sq8", "pca512-sq8", "pca768-sq8")
TITLES = {"index": "Compact reference index", "index-tracker": "Compact reference index under the tracker",
          "rescore": "Compact index with exact re-scoring: 1-NN and the 4 m temporal constraint",
          "layout": "CNN thread and batch layout",
          "int8": "CNN in int8 (static quantization): speed and leave-one-video-out accuracy",
          "stages": "Time per stage", "geometry": "Geometry: local features, verification, odometry", "run": "End to end: a new video against cached references",
          "run-all": "End to end, everything on: a new video against cached references",
          "first": "End to end: first run from an empty cache"}
KEEP_TRAJECTORIES: Path | None = None  # --keep-trajectories DIR
FRAMES_PER_STORE = 13000  # the size budget: <= 16 MB per 13,000 reference frames


def header(title: str, argv) -> str:
    load = os.getloadavg()[0]
    busy = (f"**the cores were shared with other jobs** (load average at start {load:.1f}): absolute times are "
            "disturbed, compare rows of the same table (same run, same frames)") if load > 1.5 else (
            f"no other job (load average at start {load:.1f})")
    return (f"## {title}\n\n- command: `python evaluation/speed_benchmark.py {' '.join(argv)}`\n"
            f"- machine: {machine()}; {busy}\n"
            f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}\n\n")


# ---------------------------------------------------------------------------- index

def index_section(ds, cache: Path, variants, k: int) -> str:
    store = FeatureStore(EfficientNetLite0(cache_dir=cache), cache)
    feats = {v: store.video_features(ds.video(v)) for v in ds.labelled_ids}
    rows, per_video = [], {}
    for name in variants:
        pe_all, fit_s, search_s, n_q, nbytes, n_ref = [], 0.0, 0.0, 0, [], []
        for video, refs in lovo_folds(ds):
            t0 = time.perf_counter()
            index = build_index(refs, [feats[r.video_id] for r in refs], name)
            fit_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            idx, _ = index.top_k(feats[video.video_id], k)
            search_s += time.perf_counter() - t0
            n_q += len(video)
            pe = position_error_m(index.pos_m[idx[:, 0]], video.pos_m)
            pe_all.append(pe)
            per_video[(name, video.video_id)] = pe
            nbytes.append(index.nbytes)
            n_ref.append(len(index))
        pe = np.concatenate(pe_all)
        # bytes per 13,000 frames: the per-frame part scaled, the fixed part (PCA, codebooks) once
        per_frame = (nbytes[0] - nbytes[1]) / (n_ref[0] - n_ref[1]) if n_ref[0] != n_ref[1] else nbytes[0] / n_ref[0]
        fixed = nbytes[0] - per_frame * n_ref[0]
        rows.append((name, ErrorStats.from_errors(pe, np.zeros_like(pe)), per_frame, fixed,
                     (fixed + per_frame * FRAMES_PER_STORE) / 1e6, fit_s / len(nbytes), 1e3 * search_s / n_q))
    base = rows[0][1].pos_mean_m if rows and rows[0][0] == "exact" else None
    out = [f"Leave-one-video-out over videos {','.join(map(str, ds.labelled_ids))} (cnn, no tracker, top-1 "
           f"of a top-{k} search); the index of each fold is fitted on that fold's reference videos only. "
           f"Size: bytes per reference frame (codes + pose), fixed bytes (PCA mean and components, PQ "
           f"codebooks, float32), and the total for {FRAMES_PER_STORE:,} frames (target <= 16 MB). "
           "Loss: pooled mean position error relative to exact (target <= 5 %).\n",
           "| index | mean pos err (m) | median (m) | p95 (m) | >2 m | loss vs exact | bytes/frame | fixed bytes | "
           f"MB per {FRAMES_PER_STORE:,} frames | fit s/fold | search ms/frame | targets |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s, pf, fx, mb, fit, srch in rows:
        loss = (s.pos_mean_m / base - 1) if base else float("nan")
        ok = "size ok" if mb <= 16 else "size MISSED"
        ok += ", accuracy ok" if loss <= 0.05 else ", accuracy MISSED"
        out.append(f"| {name}{' (default)' if name == DEFAULT_INDEX else ''} | {s.pos_mean_m:.3f} | "
                   f"{s.pos_median_m:.3f} | {s.pos_p95_m:.3f} | {100 * s.frac_pos_over_2m:.2f} % | "
                   f"{100 * loss:+.1f} % | {pf:.0f} | {fx:,.0f} | {mb:.1f} | {fit:.2f} | {srch:.3f} | {ok} |")
    out.append("\nPer video: mean / median position error (m)\n")
    vids = list(ds.labelled_ids)
    out.append("| index | " + " | ".join(f"video {v}" for v in vids) + " |")
    out.append("|---|" + "---|" * len(vids))
    for name, *_ in rows:
        out.append(f"| {name} | " + " | ".join(f"{per_video[(name, v)].mean():.3f} / "
                                                f"{np.median(per_video[(name, v)]):.3f}" for v in vids) + " |")
    return "\n".join(out) + "\n"


def index_tracker_section(ds, cache: Path, variants, tracker: str, k: int, seed: int) -> str:
    """The same leave-one-video-out with ``tracker`` on top: every retrieval of a fold
    (the query's and its calibration pairs') uses the index variant."""
    import carttrack.localizers.retrieval as retrieval
    from carttrack.protocol import evaluate_lovo
    default = retrieval.DEFAULT_INDEX
    res = {}
    try:
        for name in variants:
            retrieval.DEFAULT_INDEX = name  # make_localizer reads it at call time: query and calibration alike
            t0 = time.perf_counter()
            res[name] = (evaluate_lovo(ds, ["cnn"], [tracker], k, cache, seed, progress=False),
                         time.perf_counter() - t0)
    finally:
        retrieval.DEFAULT_INDEX = default
    vids = list(ds.labelled_ids)
    m = f"cnn+{tracker}"
    out = [f"`cnn+{tracker}` leave-one-video-out over videos {','.join(map(str, vids))}, each variant used for "
           "the query's retrieval and for the calibration pairs. Mean / median position error (m), mean "
           "orientation error (deg).\n",
           "| index | pooled | " + " | ".join(f"video {v}" for v in vids) + " | wall s |",
           "|---|---|" + "---|" * len(vids) + "---|"]
    for name, (ev, secs) in res.items():
        a = ev.stats(m)
        out.append(f"| {name} | {a.pos_mean_m:.3f} / {a.pos_median_m:.3f} / {a.ori_mean_deg:.2f} | " + " | ".join(
            f"{ev.stats(m, v).pos_mean_m:.3f} / {ev.stats(m, v).pos_median_m:.3f}" for v in vids) + f" | {secs:.0f} |")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- layout

def images_per_s(ex: EfficientNetLite0, batch: np.ndarray, n_images: int) -> float:
    """Images/s of ``ex.pooled`` on ``batch``; ``ex.streams`` > 1: that many Python threads
    call it side by side (as ``extract`` does), each on its share of the batches."""
    ex.pooled(batch[:ex.batch_size])  # warm up
    if ex.streams == 1:
        n, t0 = 0, time.perf_counter()
        while n < n_images:
            ex.pooled(batch[:ex.batch_size])
            n += ex.batch_size
        return n / (time.perf_counter() - t0)
    from concurrent.futures import ThreadPoolExecutor
    per = -(-n_images // (ex.batch_size * ex.streams))  # batches per stream

    def stream(_):
        for _ in range(per):
            ex.pooled(batch[:ex.batch_size])
    t0 = time.perf_counter()
    with ThreadPoolExecutor(ex.streams) as pool:
        list(pool.map(stream, range(ex.streams)))
    return per * ex.streams * ex.batch_size / (time.perf_counter() - t0)


def layout_section(ds, cache: Path, video_id: int, n_images: int, rounds: int = 3) -> str:
    v = ds.video(video_id)
    batch = np.stack([read_image_rgb(p, n) for p, n in zip(v.image_paths[:32], v.names[:32])])
    from carttrack.inference import make_session, model_key
    base = EfficientNetLite0(cache_dir=cache)
    base.session()  # exported into the cache if needed
    model = cache / "models" / "onnx" / f"{base.name}-{model_key(base.params)}.onnx"
    # (backend, intra-op threads, spinning, streams)
    configs = (("onnx", 1, False, 1), ("onnx", 2, False, 1), ("onnx", 2, True, 1), ("onnx", 1, False, 2),
               ("torch", 2, False, 1))
    sizes = (1, 4, 8, 16, 32)
    extractors = {}
    for backend, threads, spin, streams in configs:
        for bs in sizes:
            ex = EfficientNetLite0(backend=backend, batch_size=bs, threads=threads, cache_dir=cache, streams=streams)
            if backend == "onnx":  # spinning or blocking as the row says, whatever the default
                ex._session = make_session(model, threads, spinning=spin)
            extractors[(backend, threads, spin, streams, bs)] = ex
    rates = {c: [] for c in extractors}
    for _ in range(rounds):  # interleaved rounds: the other jobs' load drifts over all configs alike
        for c, ex in extractors.items():
            rates[c].append(images_per_s(ex, batch, n_images // 4 if c[0] == "torch" else n_images))
    out = [f"Images/s by backend, intra-op threads and batch size on real frames of video {video_id}: the "
           f"median of {rounds} interleaved rounds of {n_images} images ({n_images // 4} for PyTorch).\n",
           "| backend | threads | " + " | ".join(f"batch {b}" for b in sizes) + " |", "|---|---|" + "---|" * len(sizes)]
    for backend, threads, spin, streams in configs:
        what = {"torch": " eager", "onnx": ", spinning threads" if spin else ", blocking threads"}[backend]
        if streams > 1:
            what += f", {streams} streams (batches side by side from {streams} Python threads, one session)"
        out.append(f"| {backend}{what} | {threads} | " + " | ".join(
            f"{np.median(rates[(backend, threads, spin, streams, b)]):.0f}" for b in sizes) + " |")
    out.append(f"\nDefault layout: {EfficientNetLite0.DEFAULT_LAYOUT} "
               "(backend -> (batch size, intra-op threads, streams)).\n")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- int8

def int8_calibration(ds) -> tuple[list[Path], str]:
    """The int8 model's calibration images: 160 frames evenly spaced over the videos that
    are never a query of the leave-one-video-out protocol (the unlabelled ones), so no
    query's frames are in the calibration (images only: labels are never used)."""
    from carttrack.quantize import calibration_sample
    vids = [v for v in sorted(ds.videos) if v not in ds.labelled_ids]
    if not vids:  # every video is labelled: the first one's frames (it is a query of one fold)
        vids = list(ds.labelled_ids)[:1]
    paths = calibration_sample([p for v in vids for p in ds.video(v).image_paths])
    return paths, f"{len(paths)} frames evenly spaced over video{'s' if len(vids) > 1 else ''} {','.join(map(str, vids))}"


def _cpu_rate(ex: EfficientNetLite0, batch: np.ndarray, n_images: int) -> tuple[float, float]:
    """(images/s wall, CPU ms per image) of ``ex.pooled`` on ``batch``."""
    ex.pooled(batch[:ex.batch_size])  # warm up
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while n < n_images:
        ex.pooled(batch[n % len(batch):n % len(batch) + ex.batch_size])
        n += ex.batch_size
    return n / (time.perf_counter() - t0), 1e3 * (time.process_time() - c0) / n


def int8_section(ds, cache: Path, video_id: int, tracker: str, k: int, seed: int, rounds: int = 3,
                 n_images: int = 256) -> str:
    """Float32 vs int8 (static quantization, :mod:`carttrack.quantize`): speed on the same
    frames (interleaved rounds), descriptor change, and leave-one-video-out accuracy of
    1-NN and of ``cnn+tracker`` (query and calibration pairs on the same precision)."""
    import carttrack.localizers.registry as registry
    from carttrack.protocol import evaluate_lovo
    cal, cal_what = int8_calibration(ds)

    def make(precision, **kw):
        return EfficientNetLite0(cache_dir=cache, precision=precision,
                                 calibration=cal if precision == "int8" else None, **kw)
    v = ds.video(video_id)
    frames = np.stack([read_image_rgb(p, n) for p, n in zip(v.image_paths[:n_images], v.names[:n_images])])
    t0 = time.perf_counter()
    make("int8").session()  # quantized into the cache if needed
    quant_s = time.perf_counter() - t0
    layouts = [(p, th, bs) for p in ("float32", "int8") for th in (1, 2) for bs in (1, 8)]
    exs = {c: make(c[0], threads=c[1], batch_size=c[2]) for c in layouts}
    rates = {c: [] for c in layouts}
    for _ in range(rounds):
        for c, ex in exs.items():
            rates[c].append(_cpu_rate(ex, frames, n_images))
    feats = {}
    for prec in ("float32", "int8"):
        store = FeatureStore(make(prec), cache)
        t0, c0 = time.perf_counter(), time.process_time()
        feats[prec] = {r: np.asarray(store.video_features(ds.video(r))) for r in ds.labelled_ids}
        log_s = (time.perf_counter() - t0, time.process_time() - c0)
        if prec == "int8":
            int8_extract = log_s
    cos = np.concatenate([(feats["float32"][r] * feats["int8"][r]).sum(1) for r in ds.labelled_ids])
    nn, per_video = {}, {}
    for prec in ("float32", "int8"):
        pe_all = []
        for video, refs in lovo_folds(ds):
            index = build_index(refs, [feats[prec][r.video_id] for r in refs], "exact")
            idx, _ = index.top_k(feats[prec][video.video_id], k)
            pe = position_error_m(index.pos_m[idx[:, 0]], video.pos_m)
            pe_all.append(pe)
            per_video[(prec, video.video_id)] = pe
        nn[prec] = ErrorStats.from_errors(np.concatenate(pe_all), np.zeros(sum(map(len, pe_all))))
    base_factory = registry.EfficientNetLite0

    def int8_factory(*a, **kw):
        if kw.get("precision", "float32") == "float32" and kw.get("backend", "onnx") == "onnx":
            kw.update(precision="int8", calibration=cal)
        return base_factory(*a, **kw)
    trk = {}
    for prec in ("float32", "int8"):
        t0 = time.perf_counter()
        with _patched(registry, "EfficientNetLite0", int8_factory if prec == "int8" else base_factory):
            trk[prec] = (evaluate_lovo(ds, ["cnn"], [tracker], k, cache, seed, progress=False,
                                       calibrate_covariance=False), time.perf_counter() - t0)
    vids = list(ds.labelled_ids)
    m = f"cnn+{tracker}"
    out = [f"Calibration of the int8 model: {cal_what} (quantized in {quant_s:.1f} s; cached afterwards). "
           f"Settings: `{__import__('carttrack.quantize', fromlist=['QUANT']).QUANT}`.\n",
           f"**Speed** on the first {n_images} frames of video {video_id} (decoded, in memory): `EfficientNetLite0.pooled`, "
           f"the best of {rounds} interleaved rounds; CPU: this process's CPU time per image (all threads).\n",
           "| precision | threads | batch | images/s (wall) | CPU ms per image |", "|---|---|---|---|---|"]
    for c in layouts:
        w = max(r[0] for r in rates[c])
        cpu = min(r[1] for r in rates[c])
        out.append(f"| {c[0]} | {c[1]} | {c[2]} | {w:.0f} | {cpu:.2f} |")
    out.append(f"\nint8 features of the {len(cos)} frames of videos {','.join(map(str, vids))} (decode + network, "
               f"pipelined, default layout): {int8_extract[0]:.0f} s wall, {int8_extract[1]:.0f} CPU-s "
               "(absent from the cache before this run, else ~0).\n")
    out.append(f"**Descriptors**: cosine between the float32 and int8 descriptor of each frame: min {cos.min():.4f}, "
               f"mean {cos.mean():.5f}, 1st percentile {np.percentile(cos, 1):.4f} (not within float tolerance: "
               "int8 features are cached under their own key).\n")
    out.append(f"**Accuracy**, leave-one-video-out over videos {','.join(map(str, vids))}: 1-NN (exact index, top-1 of "
               f"top-{k}) and `{m}` (the query's retrieval and the calibration pairs on the same precision, `evaluate`'s defaults: geometric verification and visual odometry on; "
               "covariance calibration off: it does not move positions). Mean position error (m) pooled and per "
               "video; loss relative to float32 (allowed <= 5 %).\n")
    out.append("| method | precision | pooled mean (m) | median (m) | loss vs float32 | " +
               " | ".join(f"video {x}" for x in vids) + " | wall s |")
    out.append("|---|---|---|---|---|" + "---|" * len(vids) + "---|")
    for prec in ("float32", "int8"):
        a = nn[prec]
        loss = 100 * (a.pos_mean_m / nn["float32"].pos_mean_m - 1)
        out.append(f"| 1-NN | {prec} | {a.pos_mean_m:.3f} | {a.pos_median_m:.3f} | {loss:+.1f} % | " + " | ".join(
            f"{per_video[(prec, x)].mean():.3f}" for x in vids) + " | |")
    for prec in ("float32", "int8"):
        ev, secs = trk[prec]
        a = ev.stats(m)
        loss = 100 * (a.pos_mean_m / trk["float32"][0].stats(m).pos_mean_m - 1)
        out.append(f"| {m} | {prec} | {a.pos_mean_m:.3f} | {a.pos_median_m:.3f} | {loss:+.1f} % | " + " | ".join(
            f"{ev.stats(m, x).pos_mean_m:.3f}" for x in vids) + f" | {secs:.0f} |")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- stages

StageFn = Callable[[dict], tuple[float, int, str]]
STAGES: list[tuple[str, StageFn]] = []


def stage(name: str):
    """Register a stage: ``fn(ctx) -> (seconds, frames, note)``; ``ctx`` holds the dataset,
    cache, query video, frames, and what earlier stages left (e.g. ``ctx["images"]``)."""
    def deco(fn: StageFn) -> StageFn:
        STAGES.append((name, fn))
        return fn
    return deco


def _timed(fn, *a):
    t0 = time.perf_counter()
    r = fn(*a)
    return time.perf_counter() - t0, r


@stage("image decode (cv2.imread, RGB)")
def _decode(ctx):
    v, n = ctx["video"], ctx["n"]
    secs, imgs = _timed(lambda: np.stack([read_image_rgb(p, nm) for p, nm in zip(v.image_paths[:n], v.names[:n])]))
    ctx["images"] = imgs
    return secs, n, ""


def _cnn(ctx, backend):
    ex = EfficientNetLite0(backend=backend, cache_dir=ctx["cache"])
    imgs = ctx["images"]
    ex.pooled(imgs[:ex.batch_size])  # load / warm up: not timed
    t0 = time.perf_counter()
    for s in range(0, len(imgs), ex.batch_size):
        ex.pooled(imgs[s:s + ex.batch_size])
    return time.perf_counter() - t0, len(imgs), f"batch {ex.batch_size}, threads {ex.threads or 'default'}"


@stage("CNN forward, PyTorch eager")
def _cnn_torch(ctx):
    return _cnn(ctx, "torch")


@stage("CNN forward, ONNX Runtime")
def _cnn_onnx(ctx):
    return _cnn(ctx, "onnx")


@stage("query features end to end: decode + ONNX Runtime, pipelined (EfficientNetLite0.extract)")
def _extract(ctx):
    v, n = ctx["video"], ctx["n"]
    ex = EfficientNetLite0(cache_dir=ctx["cache"])
    ex.session()  # loaded, not timed
    secs, _ = _timed(ex.extract, v.image_paths[:n], v.names[:n])
    return secs, n, (f"default layout (batch {ex.batch_size}, threads {ex.threads}, {ex.streams} stream): the next "
                     "batch decoded in a thread while the network runs")


@stage("query features end to end, 2 streams: decode + ONNX Runtime (EfficientNetLite0.extract, streams=2)")
def _extract_streams(ctx):
    v, n = ctx["video"], ctx["n"]
    ex = EfficientNetLite0(cache_dir=ctx["cache"], threads=1, streams=2)
    ex.session()  # loaded, not timed
    secs, _ = _timed(ex.extract, v.image_paths[:n], v.names[:n])
    return secs, n, (f"batch {ex.batch_size}, {ex.streams} Python threads each decoding a batch and running it on the "
                     f"one {ex.threads}-thread session (the same descriptors bit for bit)")


@stage("cached features of the references, first time in a process: hash every image, load + checksum the npz, "
       "memory-map it")
def _cache_load(ctx):
    import carttrack.cache as cache_mod
    import carttrack.features as features_mod
    cache_mod._FILE_DIGESTS.clear()
    features_mod._VERIFIED_ENTRIES.clear()
    store = FeatureStore(EfficientNetLite0(cache_dir=ctx["cache"]), ctx["cache"])
    secs, _ = _timed(lambda: [store.mapped_video_features(r) for r in ctx["refs"]])
    return secs, len(ctx["query"]), (f"{sum(len(r) for r in ctx['refs'])} reference frames once; per query "
                                     "frame")


@stage("the same again (what `run`'s other 4 loads of each reference video cost): memoised image digests "
       "(one stat per image), the checked entry memory-mapped")
def _cache_load_again(ctx):
    store = FeatureStore(EfficientNetLite0(cache_dir=ctx["cache"]), ctx["cache"])
    secs, _ = _timed(lambda: [store.mapped_video_features(r) for r in ctx["refs"]])
    cold = FeatureStore(EfficientNetLite0(cache_dir=ctx["cache"]), ctx["cache"])
    import carttrack.cache as cache_mod
    saved = dict(cache_mod._FILE_DIGESTS)
    cache_mod._FILE_DIGESTS.clear()
    before, _ = _timed(lambda: [cold.video_features(r) for r in ctx["refs"]])  # each image hashed, npz loaded
    cache_mod._FILE_DIGESTS.update(saved)
    return secs, len(ctx["query"]), (f"before this branch every load hashed every image and loaded the npz "
                                     f"again: {1e3 * before / len(ctx['query']):.3f} ms per query frame in "
                                     "this run")


def _retrieval(ctx, index_name):
    refs, cache = ctx["refs"], ctx["cache"]
    store = FeatureStore(EfficientNetLite0(cache_dir=cache), cache)
    feats = [store.video_features(r) for r in refs]
    fit_s, index = _timed(build_index, refs, feats, index_name)  # no cache: a fresh fit
    q = ctx["query_features"]
    secs, _ = _timed(index.top_k, q, ctx["k"])
    return secs, len(q), (f"{len(index)} references, {index.nbytes / 2 ** 20:.1f} MiB, fit {fit_s:.2f} s "
                          "(once per reference set; a PCA is cached)")


@stage("retrieval top-10, exact float32")
def _ret_exact(ctx):
    return _retrieval(ctx, "exact")


@stage("retrieval top-10, default index")
def _ret_default(ctx):
    s, n, note = _retrieval(ctx, DEFAULT_INDEX)
    return s, n, f"{DEFAULT_INDEX}; {note}"


@stage("calibration pairs (each reference video against the others), per query frame")
def _calibration(ctx):
    from carttrack.protocol import calibration_pairs
    first, _ = _timed(calibration_pairs, "cnn", ctx["refs"], ctx["cache"], ctx["k"])  # may fit and cache PCAs
    secs, pairs = _timed(calibration_pairs, "cnn", ctx["refs"], ctx["cache"], ctx["k"])
    ctx["pairs"] = pairs
    return secs, len(ctx["query"]), (f"{len(pairs)} pairs, {sum(len(m) for m, _ in pairs)} frames localized; "
                                     f"second call (the first, {first:.1f} s, also fitted and cached any missing PCA)")


@stage("tracker (incl. its calibration fit)")
def _tracker(ctx):
    from carttrack.localizers.registry import make_localizer
    from carttrack.trackers import StoreContext, make_tracker
    refs = ctx["refs"]
    loc = make_localizer("cnn", ctx["cache"], k=ctx["k"]).fit(refs)
    meas = loc.localize(ctx["query"])
    sc = StoreContext(np.concatenate([v.pos_m for v in refs]), np.concatenate([v.heading_rad for v in refs]),
                      ctx.get("pairs", []), None, 0)
    secs, traj = _timed(make_tracker(ctx["tracker"], sc).track, meas)
    ctx["trajectory"] = traj
    return secs, len(meas), ctx["tracker"]


@stage("writing the trajectory CSV")
def _write(ctx):
    from carttrack.io import write_trajectory
    path = Path(tempfile.mkdtemp(prefix="carttrack_speed_")) / "t.csv"
    secs, _ = _timed(write_trajectory, path, ctx["trajectory"])
    shutil.rmtree(path.parent)
    return secs, len(ctx["trajectory"]), ""


def stages_section(ds, cache: Path, video_id: int, n_frames: int, k: int, tracker: str) -> str:
    video = ds.video(video_id)
    refs = reference_for(ds, video_id)
    store = FeatureStore(EfficientNetLite0(cache_dir=cache), cache)
    ctx = {"ds": ds, "cache": cache, "video": video, "query": video, "refs": refs, "k": k, "tracker": tracker,
           "n": min(n_frames, len(video)), "query_features": store.video_features(video)}
    out = [f"Query video {video_id} ({len(video)} frames) against videos {','.join(str(r.video_id) for r in refs)} "
           f"({sum(len(r) for r in refs)} reference frames, features cached). Decode and CNN on the first "
           f"{ctx['n']} frames; the other stages on the whole video. One process, stages in this order.\n",
           "| stage | ms per frame | frames | note |", "|---|---|---|---|"]
    for name, fn in STAGES:
        secs, n, note = fn(ctx)
        out.append(f"| {name} | {1e3 * secs / max(n, 1):.3f} | {n} | {note} |")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- rescoring

def _rss_kb() -> dict:
    """RssAnon / RssFile of this process (kB), from /proc/self/status."""
    out = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(("RssAnon:", "RssFile:")):
                out[line.split(":")[0]] = int(line.split()[1])
    except OSError:
        pass
    return out


def rescore_section(ds, cache: Path, k: int, rescores=(50,)) -> str:
    """1-NN and the 4 m temporal constraint, leave-one-video-out, with the exact index,
    the default compact index as it is, and the compact index whose best candidates are
    re-scored exactly from the memory-mapped feature cache."""
    from carttrack.localizers.retrieval import RetrievalLocalizer
    store = FeatureStore(EfficientNetLite0(cache_dir=cache), cache)
    variants = [("exact", "exact", 0), (DEFAULT_INDEX, DEFAULT_INDEX, 0)] + \
        [(f"{DEFAULT_INDEX} + exact re-scoring of the best {r}", DEFAULT_INDEX, r) for r in rescores]
    errs, secs, mem = {}, {}, {}
    for label, index, rescore in variants:
        for video, refs in lovo_folds(ds):
            loc = RetrievalLocalizer(store, k=k, index=index, rescore=rescore)
            before = _rss_kb()
            loc.fit(refs)
            for method in ("none", "tc"):
                t0 = time.perf_counter()
                m = loc.localize_tc(video) if method == "tc" else loc.localize(video)
                secs[(label, method)] = secs.get((label, method), 0.0) + time.perf_counter() - t0
                errs[(label, method, video.video_id)] = position_error_m(m.best().pos_m, video.pos_m)
            after = _rss_kb()
            rows = getattr(loc.index, "exact_rows", None)
            mem.setdefault(label, []).append((loc.index.nbytes, len(loc.index),
                                              0 if rows is None else sum(p.nbytes for p in rows.parts),
                                              0 if rows is None else rows.nbytes,
                                              after.get("RssFile", 0) - before.get("RssFile", 0),
                                              after.get("RssAnon", 0) - before.get("RssAnon", 0)))
            del loc
    vids = list(ds.labelled_ids)
    n_frames = sum(len(ds.video(v)) for v in vids)
    out = [f"Leave-one-video-out over videos {','.join(map(str, vids))} (cnn, top-{k}; `none`: 1-NN, `tc`: the "
           "paper's 4 m temporal constraint). Position error of the top candidate, pooled over the "
           f"{n_frames} frames, and per video (mean / median). Memory per fold: the index (codes + poses + "
           "quantizer) in process memory; the exact rows memory-mapped from the feature cache (pages read on "
           "access: page cache, reclaimable, shared with every process reading the cache); the change of this "
           "process's file-backed and anonymous resident memory over fit + both searches (mean of the folds; "
           "the first fold also pays the imports).\n",
           "| index | method | mean (m) | median (m) | > 2 m | per video: " + ", ".join(map(str, vids)) +
           " | ms/frame | index MB per 13,000 frames | exact rows mapped (MB, fold) | rows in memory (MB) | "
           "RssFile +MB | RssAnon +MB |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, _, _ in variants:
        ms = mem[label]
        nb = np.array([x[0] for x in ms], float)
        nr = np.array([x[1] for x in ms], float)
        per_frame = np.polyfit(nr, nb, 1) if len(set(nr)) > 1 else (nb[0] / nr[0], 0.0)
        mb13 = (per_frame[0] * FRAMES_PER_STORE + per_frame[1]) / 1e6
        for method in ("none", "tc"):
            pe = np.concatenate([errs[(label, method, v)] for v in vids])
            pv = ", ".join(f"{errs[(label, method, v)].mean():.3f} / {np.median(errs[(label, method, v)]):.3f}"
                           for v in vids)
            out.append(f"| {label} | {method} | {pe.mean():.3f} | {np.median(pe):.3f} | "
                       f"{100 * np.mean(pe > 2):.2f} % | {pv} | {1e3 * secs[(label, method)] / n_frames:.3f} | "
                       f"{mb13:.1f} | {np.mean([x[2] for x in ms]) / 1e6:.1f} | "
                       f"{np.mean([x[3] for x in ms]) / 1e6:.1f} | {np.mean([x[4] for x in ms]) / 1024:.1f} | "
                       f"{np.mean([x[5] for x in ms]) / 1024:.1f} |")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- geometry

def _median_rounds(fns: dict, rounds: int) -> tuple[dict, dict]:
    """Wall and CPU (this process, all threads) seconds of each ``fns[label]()`` in
    ``rounds`` interleaved rounds: two dicts label -> list."""
    wall = {label: [] for label in fns}
    cpu = {label: [] for label in fns}
    for _ in range(rounds):
        for label, fn in fns.items():
            c0 = time.process_time()
            wall[label].append(_timed(fn)[0])
            cpu[label].append(time.process_time() - c0)
    return wall, cpu


def geometry_section(ds, cache: Path, video_id: int, n_frames: int, k: int, rounds: int = 3) -> str:
    """Per frame: SIFT extraction, verification of K candidates (fresh: no memo, no
    disk cache) and visual odometry of consecutive frames, each with numpy's BLAS limited
    to one thread (the default) and threaded (the previous behaviour), in interleaved
    rounds on the same frames; local features of the references from the cache."""
    import contextlib

    import carttrack.geometry.odometry as odo_mod
    import carttrack.geometry.verification as ver_mod
    from threadpoolctl import threadpool_info

    from carttrack.geometry.local_features import LocalFeatureSet, SiftExtractor
    from carttrack.geometry.odometry import VisualOdometry
    from carttrack.geometry.service import GeometricVerification
    from carttrack.geometry.verification import Verifier
    from carttrack.localizers.registry import make_localizer
    from carttrack.measurement import Measurements
    video, refs = ds.video(video_id), reference_for(ds, video_id)
    n = min(n_frames, len(video))
    geo = GeometricVerification(cache_dir=cache)
    m = make_localizer("cnn", cache, k=k).fit(refs).localize(video)
    meas = Measurements(m.names[:n], m.t_s[:n], m.pos_m[:n], m.heading_rad[:n], m.score[:n], m.valid[:n], None,
                        m.ref_index[:n], m.source)
    cam = geo.camera(refs)
    qf = geo.store.video_features(video)
    q = LocalFeatureSet(qf.names[:n], qf.offsets[:n + 1], qf.keypoints_px, qf.descriptors)
    rf = geo.store.videos_features(refs)
    ex = SiftExtractor(geo.cfg.local_features)
    paths, names = video.image_paths[:n], video.names[:n]
    ex.extract(paths[:5], names[:5])  # warm up
    t_sift = _timed(ex.extract, paths, names)[0] / n
    vo = VisualOdometry(cache_dir=cache)
    vcam = vo.camera(refs)
    pairs = np.column_stack([np.arange(n - 1), np.arange(1, n)])
    timing = {}

    def verify():
        ver = Verifier(geo.cfg.verify, cam, None, geo.store.extractor.params)
        ver.verify(meas, q, rf)
        if ver_mod.one_blas_thread is not contextlib.nullcontext:  # the default's split
            timing.update({key: ver.timing[key] / n for key in ("pairs", "match_s", "geometry_s")})

    def odometry():
        vo.raw_steps(q, video.t_s[:n], pairs, vcam)

    def unlimited(fn):
        def run():
            with contextlib.ExitStack() as st:
                for mod in (ver_mod, odo_mod):
                    st.enter_context(_patched(mod, "one_blas_thread", contextlib.nullcontext))
                fn()
        return run

    res, cpu = _median_rounds({"verify-1": verify, "verify-T": unlimited(verify), "odo-1": odometry,
                               "odo-T": unlimited(odometry)}, rounds)
    blas = max((i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"), default=0)
    ms = {label: 1e3 * float(np.median(v)) / n for label, v in res.items()}
    ms_pair = {label: v * n / (n - 1) for label, v in ms.items() if label.startswith("odo")}
    cpu_ms = {label: 1e3 * float(np.median(v)) / (n if label.startswith("verify") else n - 1)
              for label, v in cpu.items()}
    rows = [f"Query video {video_id}, first {n} frames, against videos {','.join(str(r.video_id) for r in refs)} "
            f"(their local features cached). Median of {rounds} interleaved rounds; BLAS threaded = "
            f"{blas} threads (numpy's default here). Verification: fresh verifier (no memo, no disk cache), "
            f"{timing['pairs']:.1f} pairs per frame. Odometry: `VisualOdometry.raw_steps` of the {n - 1} "
            "consecutive pairs (matching + essential matrix; local features in memory).\n",
            "CPU: this process's CPU time (all its threads) per frame, what an idle core would take.\n",
            "| stage | wall ms, one BLAS thread (default) | wall ms, BLAS threaded (before) | wall ratio | "
            "CPU ms, one thread | CPU ms, threaded | target (wall) |", "|---|---|---|---|---|---|---|",
            f"| local features (SIFT, {geo.cfg.local_features.max_keypoints} keypoints; decode + detect + "
            f"describe), per image | {1e3 * t_sift:.1f} | | | | | extracted once per frame, cached |",
            f"| verification of K = {min(geo.cfg.verify.top_k, k)} candidates, per frame | {ms['verify-1']:.1f} | "
            f"{ms['verify-T']:.1f} | {ms['verify-T'] / ms['verify-1']:.1f}x | {cpu_ms['verify-1']:.1f} | "
            f"{cpu_ms['verify-T']:.1f} | <= 25 ms: {'ok' if ms['verify-1'] <= 25 else 'MISSED'} |",
            f"| visual odometry, per frame pair | {ms_pair['odo-1']:.1f} | {ms_pair['odo-T']:.1f} | "
            f"{ms_pair['odo-T'] / ms_pair['odo-1']:.1f}x | {cpu_ms['odo-1']:.1f} | {cpu_ms['odo-T']:.1f} | "
            f"<= 15 ms: {'ok' if ms_pair['odo-1'] <= 15 else 'MISSED'} |",
            "", f"Verification split (last round, one thread): matching {1e3 * timing['match_s']:.1f} ms/frame, "
            f"essential matrix + pose {1e3 * timing['geometry_s']:.1f} ms/frame.",
            "", "Wall seconds per round: " + "; ".join(f"{label} " + ", ".join(f"{x:.2f}" for x in v)
                                                       for label, v in res.items())]
    return "\n".join(rows) + "\n"


@contextlib.contextmanager
def _patched(mod, name, value):
    old = getattr(mod, name)
    setattr(mod, name, value)
    try:
        yield
    finally:
        setattr(mod, name, old)


# ---------------------------------------------------------------------------- end to end

def timed_run(args_list: list[str], cache: Path) -> dict:
    """``carttrack run ...`` under /usr/bin/time -v: wall seconds, peak RSS, stdout."""
    cmd = [sys.executable, "-m", "carttrack.cli", "run", *args_list, "--cache", str(cache), "--no-progress"]
    timer = ["/usr/bin/time", "-v"] if Path("/usr/bin/time").is_file() else []
    t0 = time.perf_counter()
    p = subprocess.run(timer + cmd, capture_output=True, text=True, cwd=HERE.parent)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr[-2000:]}")
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr)
    cpu = [float(x) for x in re.findall(r"(?:User|System) time \(seconds\): ([\d.]+)", p.stderr)]
    return {"wall_s": wall, "peak_mb": int(m.group(1)) / 1024 if m else float("nan"), "stdout": p.stdout,
            "cpu_s": sum(cpu) if cpu else float("nan"),
            "cmd": " ".join(["carttrack", "run", *args_list, "--cache", str(cache), "--no-progress"])}


def reference_cache(ds, cache: Path, video_id: int, dest: Path, geometry: bool = False,
                    tracker: str = "smoother", precision: str = "float32") -> None:
    """A cache holding only what derives from the reference videos: their features and
    the exported model (copied from ``cache``), the default index's PCA of the
    reference set and of each leave-one-out subset (the calibration pairs' indexes),
    the calibration pairs' localizations and the measurement model fitted on them
    (``tracker``'s), all computed here on the references alone. With ``geometry`` also
    the references' local features (linked from ``cache``), the camera calibrated on
    them, the odometry sigmas, and the pairs verified and with their odometry (as
    ``run`` with everything on uses them). The query video is new to it. ``precision``
    ``int8``: all of it for ``run --cnn-precision int8`` (the int8 model calibrated on the
    reference frames, as ``run`` calibrates it)."""
    opts = {}
    if precision != "float32":
        from carttrack.quantize import calibration_sample
        opts = {"precision": precision,
                "calibration": calibration_sample([p for r in reference_for(ds, video_id) for p in r.image_paths])}
    ex = EfficientNetLite0(cache_dir=cache, **opts)
    ex.session()  # export (and quantize) once into the source cache if needed
    src = FeatureStore(ex, cache)
    dst = FeatureStore(EfficientNetLite0(cache_dir=dest, **opts), dest)
    from carttrack.cache import hash_files
    for r in reference_for(ds, video_id):
        src.video_features(r)
        name = f"{hash_files(r.image_paths, r.names)}.npz"
        dst.folder().mkdir(parents=True, exist_ok=True)
        shutil.copy2(src.folder() / name, dst.folder() / name)
    shutil.copytree(cache / "models" / "onnx", dest / "models" / "onnx", dirs_exist_ok=True)
    refs = reference_for(ds, video_id)
    feats = {r.video_id: dst.video_features(r) for r in refs}
    for subset in [refs] + [[o for o in refs if o is not r] for r in refs]:
        build_index(subset, [feats[o.video_id] for o in subset], DEFAULT_INDEX, cache_dir=dest)
    from carttrack.protocol import make_geometry, make_odometry, store_context
    from carttrack.trackers import make_tracker
    geo = vo = None
    if geometry:
        from carttrack.geometry.local_features import LocalFeatureStore, SiftExtractor
        geo = make_geometry(dest)
        src_lf = LocalFeatureStore(SiftExtractor(geo.cfg.local_features), cache)
        dst_lf = geo.store
        dst_lf.folder().mkdir(parents=True, exist_ok=True)
        for r in refs:
            src_lf.video_features(r)  # computed into the shared cache if missing
            name = f"{src_lf.key(r.image_paths, r.names)}.npz"
            (dst_lf.folder() / name).symlink_to(src_lf.folder() / name)
        vo = make_odometry(dest)
    # the calibration pairs (camera, verification, odometry sigmas with geometry), cached in dest,
    # the tracker's measurement model fitted on them and the covariance calibration fitted on
    # the reference runs (each pair tracked with a tracker built from the other pairs), cached in dest
    from carttrack.uncertainty import fit_covariance_calibration
    ctx = store_context("cnn", refs, dest, 10, geometry=geo, odometry=vo, localizer_options=opts)
    make_tracker(tracker, ctx)
    fit_covariance_calibration(tracker, ctx, dest)
    if vo is not None:
        # the odometry sigmas and metric scale on the whole reference set, as the query's odometry
        # uses them (the calibration pairs above use the leave-one-out subsets): from the references alone
        vo.calibration(refs)
    # the image-digest memo as the runs that made these artifacts would leave it: the reference
    # images only (this process knows every video's digests from the source cache; the query is new)
    from carttrack.cache import digest_memo_path, flush_digest_memos, release_digest_memo
    flush_digest_memos()
    release_digest_memo(dest)
    memo = digest_memo_path(dest)
    entries = json.loads(memo.read_text()) if memo.is_file() else {}
    keep = {os.fspath(p) for r in refs for p in r.image_paths}
    memo.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(memo, json.dumps({k: v for k, v in entries.items() if k in keep}))


def run_section(ds, data: Path, cache: Path, video_id: int, tracker: str, first: bool,
                geometry: bool = False, precisions=("float32",)) -> str:
    """The section's table: one row per CNN precision (``run --cnn-precision``)."""
    parts = [_run_row(ds, data, cache, video_id, tracker, first, geometry, p) for p in precisions]
    what, rows, notes = parts[0][0], [p[1] for p in parts], [p[2] for p in parts]
    return (f"{what}\n\n| command | wall s | CPU s (user + system) | result | peak memory (max RSS) |\n"
            f"|---|---|---|---|---|\n" + "\n".join(rows) + "\n\nWall time includes the Python start and the imports.\n\n"
            + "\n".join(f"- `--cnn-precision {p}`: {n}" for p, n in zip(precisions, notes)) + "\n")


def _run_row(ds, data: Path, cache: Path, video_id: int, tracker: str, first: bool, geometry: bool,
             precision: str) -> tuple[str, str, str]:
    n = len(ds.video(video_id))
    n_ref = sum(len(r) for r in reference_for(ds, video_id))
    tmp = Path(tempfile.mkdtemp(prefix="carttrack_empty_" if first else "carttrack_refs_"))
    try:
        if not first:
            t0 = time.perf_counter()
            reference_cache(ds, cache, video_id, tmp, geometry, tracker, precision)
            prep_s = time.perf_counter() - t0
        args = [str(video_id), "--data", str(data), "--tracker", tracker, "--out", str(tmp / "t.csv"), "--no-plot"]
        if not geometry:
            args += ["--no-verify", "--no-odometry"]
        if precision != "float32":
            args += ["--cnn-precision", precision]
        r = timed_run(args, tmp)
        if KEEP_TRAJECTORIES is not None:  # --keep-trajectories: for a diff against another checkout
            KEEP_TRAJECTORIES.mkdir(parents=True, exist_ok=True)
            name = f"{'first' if first else 'run-all' if geometry else 'run'}-{precision}.csv"
            shutil.copy2(tmp / "t.csv", KEEP_TRAJECTORIES / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    errs = [ln for ln in r["stdout"].splitlines() if ln.startswith("errors:")]
    cmd = re.sub(r"/tmp/carttrack_\w+", "/tmp/TMP", r["cmd"])
    if first:
        what = (f"First run from an empty cache: the ONNX export, the features of all {n_ref + n} frames "
                f"({n_ref} reference + {n} query), calibration pairs, tracker `{tracker}`, "
                "`--no-verify --no-odometry` (without the geometry).")
        target = f"{r['wall_s'] / 60:.2f} min (target <= 2 min: {'ok' if r['wall_s'] <= 120 else 'MISSED'})"
    elif geometry:
        what = (f"New video {video_id} ({n} frames) against cached references ({n_ref} frames: their CNN and local "
                "features, the camera and the odometry sigmas calibrated on them, the calibration pairs' "
                "localizations, verified, the measurement model and the covariance calibration (reference runs) "
                "fitted on them (prepared in "
                f"{prep_s:.0f} s, not counted), the cached ONNX model); everything `run` does by default: "
                f"the query's CNN features and SIFT, verification of its candidates, visual odometry of the query "
                f"and of the calibration pairs, tracker `{tracker}`.")
        fps = n / r["wall_s"]
        target = f"{fps:.1f} frames/s (target >= 40: {'ok' if fps >= 40 else 'MISSED'})"
    else:
        what = (f"New video {video_id} ({n} frames) against cached references ({n_ref} frames: their features, "
                f"the default index's PCA of the reference set and of its leave-one-out subsets, the calibration "
                f"pairs' localizations, the measurement model and the covariance calibration (the reference runs) "
                f"fitted on them, all computed on the references "
                f"alone (prepared in {prep_s:.0f} s, not counted)) and the cached ONNX model; tracker `{tracker}`, "
                "`--no-verify --no-odometry`.")
        fps = n / r["wall_s"]
        target = f"{fps:.0f} frames/s (target >= 150: {'ok' if fps >= 150 else 'MISSED'})"
    row = (f"| `{cmd}` | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | {target} | {r['peak_mb']:.0f} MB (target <= 1 GB: "
           f"{'ok' if r['peak_mb'] <= 1024 else 'MISSED'}) |")
    return what, row, errs[0] if errs else ""


# ---------------------------------------------------------------------------- main

def assemble() -> str:
    md = ["# carttrack speed and memory (issue 17)\n",
          "Written by `python evaluation/speed_benchmark.py`; each section states its own command, machine and "
          "date. The machine is 2 cores **shared with other jobs**: read ratios within a table.\n"]
    for s in SECTIONS:
        p = ARTIFACTS / f"{s}.md"
        if p.is_file():
            md.append(p.read_text())
        else:
            md.append(f"## {TITLES[s]}\n\n(not run yet)\n")
    notes = ARTIFACTS / "notes.md"  # the hand-written reading of the numbers above (dated)
    if notes.is_file():
        md.append(notes.read_text())
    return "\n".join(md)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ[DATA_ENV]) if os.environ.get(DATA_ENV) else None,
                    help=f"EgoCart-style dataset folder (default: ${DATA_ENV})")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--sections", default=",".join(SECTIONS))
    ap.add_argument("--video", type=int, default=4)
    ap.add_argument("--tracker", default="smoother")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--frames", type=int, default=512, help="frames for the decode and CNN stages")
    ap.add_argument("--rescores", default="50", help="re-scored candidates of the rescore section")
    ap.add_argument("--geometry-frames", type=int, default=150, help="frames for the geometry section")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the geometry section")
    ap.add_argument("--index-variants", default=",".join(INDEX_VARIANTS))
    ap.add_argument("--tracker-variants", default=f"exact,{DEFAULT_INDEX},pca512-f16",
                    help="index variants of index-tracker")
    ap.add_argument("--precisions", default="float32",
                    help="CNN precisions of the run, run-all and first sections, one row each (float32,int8)")
    ap.add_argument("--out", type=Path, default=HERE / "results_speed.md")
    ap.add_argument("--keep-trajectories", type=Path, default=None,
                    help="copy the trajectory CSV of every run/run-all/first row here (SECTION-PRECISION.csv)")
    args = ap.parse_args(argv)
    global KEEP_TRAJECTORIES
    KEEP_TRAJECTORIES = args.keep_trajectories
    cache = args.cache or default_cache_dir()
    if args.data is None:
        ap.error(f"no dataset: give --data DIR or set {DATA_ENV}")
    ds = load_dataset(args.data)
    for s in [x for x in args.sections.split(",") if x]:
        if s not in SECTIONS:
            ap.error(f"unknown section {s!r}; choose from {', '.join(SECTIONS)}")
        if s == "index":
            body = index_section(ds, cache, args.index_variants.split(","), args.k)
        elif s == "index-tracker":
            body = index_tracker_section(ds, cache, args.tracker_variants.split(","), args.tracker, args.k, 0)
        elif s == "layout":
            body = layout_section(ds, cache, args.video, 128)
        elif s == "int8":
            body = int8_section(ds, cache, args.video, args.tracker, args.k, 0, args.rounds)
        elif s == "rescore":
            body = rescore_section(ds, cache, args.k, tuple(int(x) for x in args.rescores.split(",")))
        elif s == "geometry":
            body = geometry_section(ds, cache, args.video, args.geometry_frames, args.k, args.rounds)
        elif s == "stages":
            body = stages_section(ds, cache, args.video, args.frames, args.k, args.tracker)
        else:
            body = run_section(ds, args.data, cache, args.video, args.tracker, first=(s == "first"),
                               geometry=(s == "run-all"), precisions=args.precisions.split(","))
        atomic_write_text(ARTIFACTS / f"{s}.md", header(TITLES[s], argv) + body)
        print(header(TITLES[s], argv) + body, flush=True)
    atomic_write_text(args.out, assemble())
    return 0


if __name__ == "__main__":
    sys.exit(main())
