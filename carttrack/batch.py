"""Many videos against one store map: ``carttrack batch MANIFEST.csv --map STORE.ctmap``.

The manifest is a CSV with a header naming ``id`` and ``frames`` (and optionally
``truth``), one video per row:

* ``id``: names the outputs (``DIR/<id>.csv`` or ``.tum``); letters, digits, ``.``,
  ``_``, ``-``; unique;
* ``frames``: a folder of frames or a video file (see :mod:`carttrack.frames`); a
  relative path is relative to the manifest's folder;
* ``truth`` (optional, may be empty): a trajectory / prediction CSV with the true pose
  of every frame (``name``, ``x``, ``y``, ``u,v`` or ``theta``), matched by frame name;
  the summary then has the errors.

Each video is one unit of work (the tracker needs the whole sequence). With Ray
(``pip install 'carttrack[ray]'``) the videos run on ``workers`` actors, each of which
loads the map once and runs its CNN / OpenCV / BLAS with ``threads`` threads; a local
Ray is started for the batch unless ``address`` names a cluster (then the map, the
frames and the output folder must be at the same paths on every node). Without Ray
(or with ``in_process``) the videos run one after another in this process.

Resumable: beside each output the worker writes ``DIR/.<id>.csv.done.json`` (``.tum.done.json``) (after the
output, atomically) with the run's key (the map's id, the run settings and a hash of
the frames' names, bytes and times) and the output's sha256; a video whose record has
the same key and whose output still has that sha256 is skipped. A video that fails
gets its one-line error in ``DIR/summary.csv`` and the others go on.

``DIR/summary.csv``: id, frames, n_frames, seconds, status (ok, skipped, failed),
fast_step_share (steps faster than 2 m/s), off_map_share (frames off the map prior's
walkable area), pos_err_mean_m, pos_err_median_m, ori_err_mean_deg (with truth),
output, error.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .cache import atomic_write_text, file_sha256, stable_hash
from .data import csv_records, short_repr
from .errors import CarttrackError, DataError

log = logging.getLogger(__name__)

SUMMARY_COLUMNS = ["id", "frames", "n_frames", "seconds", "status", "fast_step_share", "off_map_share",
                   "pos_err_mean_m", "pos_err_median_m", "ori_err_mean_deg", "output", "error"]
FIGURES = ("fast_step_share", "off_map_share", "pos_err_mean_m", "pos_err_median_m", "ori_err_mean_deg")
RECORD_VERSION = 2  # 2: outputs carry the calibrated covariance (records of 1 are redone)


@dataclass(frozen=True)
class Item:
    id: str
    frames: Path
    truth: Path | None = None
    line: int = 0


@dataclass(frozen=True)
class Settings:
    """Everything of a batch that changes a video's output (keys the resume record)."""

    tracker: str = "smoother"
    config_path: Path | None = None
    fmt: str = "csv"
    every: int = 1
    seed: int = 0
    calibrate_covariance: bool = True  # the covariance calibration of carttrack.uncertainty

    def key(self) -> dict:
        from .config import CONFIG_CLASSES, config_hash, load_config
        cfg = config_hash(load_config(self.tracker, self.config_path)) if self.tracker in CONFIG_CLASSES else None
        return {"tracker": self.tracker, "config": cfg, "format": self.fmt, "every": self.every, "seed": self.seed,
                "calibrate_covariance": self.calibrate_covariance}


def read_manifest(path: str | Path) -> list[Item]:
    """The rows of a batch manifest (see the module doc); strict."""
    from .frames import id_problem
    path = Path(path)
    if not path.exists():
        raise DataError(path, "manifest does not exist")
    header = None
    items: list[Item] = []
    seen: dict[str, int] = {}
    for lineno, fields in csv_records(path, "manifest"):
        if header is None:
            header = fields
            unknown = [c for c in header if c not in ("id", "frames", "truth")]
            if unknown or "id" not in header or "frames" not in header or len(set(header)) != len(header):
                raise DataError(path, f"header must name id and frames (and optionally truth), each once; got "
                                f"{short_repr(','.join(header))}", line=lineno)
            continue
        if len(fields) != len(header):
            raise DataError(path, f"row has {len(fields)} fields; the header has {len(header)}", line=lineno)
        r = dict(zip(header, fields))
        why = id_problem(r["id"])
        if why:
            raise DataError(path, why, line=lineno)
        if r["id"] in seen:
            raise DataError(path, f"id {r['id']!r} given twice (first on line {seen[r['id']]})", line=lineno)
        seen[r["id"]] = lineno
        if not r["frames"]:
            raise DataError(path, "frames is empty", line=lineno)
        fr = Path(r["frames"])
        fr = fr if fr.is_absolute() else path.parent / fr
        tr = r.get("truth") or None
        if tr is not None:
            tr = Path(tr) if Path(tr).is_absolute() else path.parent / tr
        items.append(Item(r["id"], fr, tr, lineno))
    if header is None:
        raise DataError(path, "empty manifest: expected a header id,frames", line=1)
    if not items:
        raise DataError(path, "manifest has no videos after its header")
    return items


def frames_fingerprint(path: Path, every: int) -> str:
    """A hash of what a run reads of ``path``: a video file's bytes, or a folder's
    frames (names, bytes) and its times.csv."""
    from .frames import IMAGE_EXTS, TIMES_FILE
    h = hashlib.sha256(f"every={every}\0".encode())
    if path.is_dir():
        for p in sorted(path.iterdir()):
            if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."):
                h.update(p.name.encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
        t = path / TIMES_FILE
        if t.is_file():
            h.update(b"times\0" + t.read_bytes())
    elif path.is_file():
        h.update(b"file\0" + file_sha256(path).encode())
    else:
        raise DataError(path, "frames path does not exist (expected a folder of frames or a video file)")
    return h.hexdigest()[:16]


def output_path(out_dir: Path, item_id: str, fmt: str) -> Path:
    return Path(out_dir) / f"{item_id}.{'tum' if fmt == 'tum' else 'csv'}"


def record_path(out_dir: Path, item_id: str, fmt: str) -> Path:
    """The resume record of one output file."""
    return Path(out_dir) / f".{output_path(out_dir, item_id, fmt).name}.done.json"


def run_key(map_id: str, settings: Settings, fingerprint: str) -> str:
    return stable_hash({"map": map_id, "run": settings.key(), "frames": fingerprint, "v": RECORD_VERSION})


def done_record(out_dir: Path, item: Item, fmt: str, key: str) -> dict | None:
    """The earlier result of ``item`` when it can be reused, else None."""
    rp, op = record_path(out_dir, item.id, fmt), output_path(out_dir, item.id, fmt)
    if not rp.is_file() or not op.is_file():
        return None
    try:
        rec = json.loads(rp.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("key") != key or rec.get("status") != "ok":
        return None
    try:
        if file_sha256(op) != rec.get("output_sha256"):
            return None
    except DataError:
        return None
    return rec


def _truth_errors(traj, truth_path: Path) -> dict:
    from .angles import wrap_rad
    from .io import read_predictions
    truth = read_predictions(truth_path)
    by = {n: i for i, n in enumerate(truth.names)}
    missing = [n for n in traj.names if n not in by]
    if missing:
        raise DataError(truth_path, f"no true pose for frame {missing[0]} (every frame of the video needs one)")
    ix = np.array([by[n] for n in traj.names])
    pe = np.hypot(*(traj.pos_m - truth.pos_m[ix, 0]).T)
    oe = np.degrees(np.abs(wrap_rad(traj.heading_rad - truth.heading_rad[ix, 0])))
    return {"pos_err_mean_m": float(pe.mean()), "pos_err_median_m": float(np.median(pe)),
            "ori_err_mean_deg": float(oe.mean())}


def set_threads(threads: int | None) -> None:
    """Threads of this process's torch, OpenCV and BLAS (a worker's share of the cores)."""
    if not threads:
        return
    import cv2
    cv2.setNumThreads(int(threads))
    try:
        import torch
        torch.set_num_threads(int(threads))
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(int(threads))
    except ImportError:
        pass


class BatchWorker:
    """Holds one loaded map and runs videos against it (a Ray actor, or in-process)."""

    def __init__(self, map_path: str, out_dir: str, settings: Settings, cache_dir: str | None = None,
                 threads: int | None = None):
        from .maprun import MapRunner
        from .storemap import StoreMap
        set_threads(threads)
        t0 = time.perf_counter()
        self.map = StoreMap.load(map_path)
        self.runner = MapRunner(self.map, Path(cache_dir) if cache_dir else None, settings.seed, threads=threads,
                                calibrate_covariance=settings.calibrate_covariance)
        self.runner.warm_up(settings.tracker, settings.config_path)  # imports and the ONNX session now, not in the first video
        self.load_s = time.perf_counter() - t0
        self.out_dir = Path(out_dir)
        self.settings = settings
        self.threads = threads

    def info(self) -> dict:
        import resource
        return {"pid": os.getpid(), "load_s": self.load_s, "threads": self.threads,
                "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}

    def run(self, item: Item, key: str) -> dict:
        """Run one video; never raises: a failure is a row with status 'failed'."""
        t0 = time.perf_counter()
        row = {"id": item.id, "frames": str(item.frames), "n_frames": "", "status": "failed", "output": "",
               "error": ""}
        try:
            from .frames import load_frames
            from .io import write_trajectory_as
            from .maprun import plausibility
            s = self.settings
            video = load_frames(item.frames, s.every, self.runner.cache_dir)
            row["n_frames"] = len(video)
            res = self.runner.run(video, s.tracker, s.config_path)
            figs = plausibility(res.trajectory, self.map.ref_pos_m)
            if item.truth is not None:
                figs.update(_truth_errors(res.trajectory, item.truth))
            out = output_path(self.out_dir, item.id, s.fmt)
            write_trajectory_as(out, res.trajectory, s.fmt)
            row.update(figs, status="ok", output=str(out))
            row["seconds"] = time.perf_counter() - t0
            atomic_write_text(record_path(self.out_dir, item.id, s.fmt), json.dumps(
                {"key": key, "status": "ok", "output_sha256": file_sha256(out), "row": row}, indent=1))
        except CarttrackError as e:
            row["error"] = str(e)
        except Exception as e:  # one bad video must not stop the batch
            log.debug("video %s failed", item.id, exc_info=True)
            row["error"] = f"{type(e).__name__}: {e}"
        row["seconds"] = time.perf_counter() - t0
        row["error"] = " ".join(str(row["error"]).split())  # one line
        from .cache import flush_digest_memos
        flush_digest_memos()  # a Ray actor may be killed without running the exit hooks
        return row


@dataclass
class BatchResult:
    rows: list[dict]
    mode: str
    workers: int
    wall_s: float
    worker_info: list[dict] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return sum(r["status"] == "failed" for r in self.rows)


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def write_summary(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, SUMMARY_COLUMNS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        out = {c: r.get(c, "") for c in SUMMARY_COLUMNS}
        for c in FIGURES + ("seconds",):
            if isinstance(out[c], float):
                out[c] = f"{out[c]:.6g}"
        w.writerow(out)
    atomic_write_text(path, buf.getvalue())


def run_batch(items: list[Item], map_path: Path, out_dir: Path, settings: Settings, cache_dir: Path | None = None,
              workers: int | None = None, address: str | None = None, in_process: bool = False,
              progress: bool = False, threads: int | None = None, notify=print) -> BatchResult:
    """Run ``items`` against the map at ``map_path``; writes the outputs and
    ``out_dir/summary.csv``; returns every row (skipped ones too)."""
    from tqdm.auto import tqdm

    from .cache import ensure_dir
    from .storemap import StoreMap, read_map_manifest
    t_start = time.perf_counter()
    map_id = read_map_manifest(map_path)["map_id"]  # enough to see which outputs are current
    ensure_dir(out_dir, "output folder")
    rows: dict[str, dict] = {}
    todo: list[tuple[Item, str]] = []
    for it in items:
        try:
            key = run_key(map_id, settings, frames_fingerprint(it.frames, settings.every))
        except (DataError, OSError) as e:  # this video fails, the others go on
            rows[it.id] = {"id": it.id, "frames": str(it.frames), "status": "failed", "seconds": 0.0,
                           "error": " ".join(str(e).split())}
            continue
        rec = done_record(out_dir, it, settings.fmt, key)
        if rec is not None:
            row = dict(rec.get("row") or {})
            row.update(id=it.id, frames=str(it.frames), status="skipped", seconds=0.0, error="")
            rows[it.id] = row
        else:
            todo.append((it, key))
    if todo:
        StoreMap.load(map_path)  # the whole map checked once before any work (one error line if damaged)
    use_ray = not in_process and ray_available()
    if not in_process and not use_ray:
        if address is not None or (workers or 1) > 1:
            raise CarttrackError("--address and --workers need Ray, which is not installed: "
                                 "pip install 'carttrack[ray]' (or leave them out to run in this process)")
        if todo:
            notify(f"ray is not installed: running the {len(todo)} video(s) one after another in this process "
                   "(pip install 'carttrack[ray]' for parallel workers)")
    if address is not None and use_ray:  # a cluster: by default one 1-thread worker per CPU of the cluster
        threads = threads or 1
        n_workers = workers
    else:
        n_workers = 1 if not use_ray else max(1, min(workers or (os.cpu_count() or 1), max(len(todo), 1)))
        if threads is None:
            threads = max(1, (os.cpu_count() or 1) // n_workers)
    info: list[dict] = []
    bar = tqdm(total=len(items), initial=len(items) - len(todo), desc="videos", unit="video", disable=not progress)
    try:
        if todo and not use_ray:
            w = BatchWorker(str(map_path), str(out_dir), settings, str(cache_dir) if cache_dir else None, threads)
            info.append(w.info())
            for it, key in todo:
                rows[it.id] = w.run(it, key)
                bar.update(1)
            info[-1] = w.info()
        elif todo:
            info, n_workers = _run_ray(todo, map_path, out_dir, settings, cache_dir, n_workers, address, threads,
                                       rows, bar)
    finally:
        bar.close()
        ordered = [rows[it.id] for it in items if it.id in rows]
        write_summary(Path(out_dir) / "summary.csv", ordered)
    mode = ("nothing to run" if not todo else "in-process" if not use_ray else
            (f"ray {address}" if address else "local ray"))
    return BatchResult(ordered, mode, (n_workers or 0) if todo else 0, time.perf_counter() - t_start, info)


def _run_ray(todo, map_path, out_dir, settings, cache_dir, n_workers, address, threads, rows, bar) -> list[dict]:
    import ray
    env = {v: str(threads) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    started = False
    if not ray.is_initialized():
        kw = dict(include_dashboard=False, log_to_driver=log.isEnabledFor(logging.INFO),
                  logging_level=logging.WARNING, configure_logging=True)
        if address is None:
            kw.update(num_cpus=n_workers * threads, object_store_memory=100 * 2 ** 20)
        ray.init(address=address, **kw)
        started = True
    try:
        if n_workers is None:
            cpus = int(ray.cluster_resources().get("CPU", 1))
            n_workers = max(1, min(cpus // threads, len(todo)))
        Actor = ray.remote(num_cpus=threads)(BatchWorker)
        args = (str(Path(map_path).resolve()), str(Path(out_dir).resolve()), settings,
                str(Path(cache_dir).resolve()) if cache_dir else None, threads)
        actors = [Actor.options(runtime_env={"env_vars": env}).remote(*args) for _ in range(n_workers)]
        queue = list(todo)
        pending = {}
        for a in actors:
            if queue:
                it, key = queue.pop(0)
                pending[a.run.remote(it, key)] = (a, it)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            a, it = pending.pop(ref)
            try:
                rows[it.id] = ray.get(ref)
            except ray.exceptions.RayError as e:  # the actor died (e.g. the map failed to load, out of memory)
                msg = " ".join(str(e).split())
                rows[it.id] = {"id": it.id, "frames": str(it.frames), "status": "failed", "seconds": "",
                               "error": f"worker failed: {msg[:500]}"}
                a = Actor.options(runtime_env={"env_vars": env}).remote(*args)
            bar.update(1)
            if queue:
                it2, key2 = queue.pop(0)
                pending[a.run.remote(it2, key2)] = (a, it2)
        infos = []
        for a in actors:
            try:
                infos.append(ray.get(a.info.remote()))
            except ray.exceptions.RayError:
                pass
        return infos, n_workers
    finally:
        if started:
            ray.shutdown()


def settings_dict(s: Settings) -> dict:
    d = asdict(s)
    d["config_path"] = str(s.config_path) if s.config_path else None
    return d
