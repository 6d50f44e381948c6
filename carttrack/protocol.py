"""The evaluation protocol: leave-one-video-out folds, the reference split of ``run``,
the cached fold localizer, the trackers' store context (calibration pairs inside the
reference set) and the leave-one-video-out runner.

Every method of one run sees the same frames and the same measurements: for each fold
the localizer is fitted once on the reference videos, the query video is localized once
per search, and every tracker consumes those same measurements.

Overall statistics pool the frames of all folds (a long video weighs more).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

from .cache import atomic_write_text, default_cache_dir, stable_hash
from .config import CONFIG_FILES, load_config
from .data import Dataset, Video
from .errors import DataError
from .io import load_measurements, save_measurements
from .localizers.registry import REGRESSION_NAMES, make_localizer
from .localizers.training import VideoKeys
from .measurement import Measurements, Trajectory
from .methods import Method, calibrates, calibration_note, search, verify_default
from .metrics import ErrorStats, frame_errors, lower_bound_errors
from .trackers import StoreContext, make_tracker

log = logging.getLogger(__name__)


# --- folds --------------------------------------------------------------------------

def lovo_folds(dataset: Dataset, videos: list[int] | None = None):
    """Yield (test video, reference videos): each labelled video against all the others."""
    ids = dataset.labelled_ids
    if len(ids) < 2:
        raise DataError(dataset.root, "leave-one-video-out needs at least two labelled videos")
    for v in videos or ():  # every test video checked before the first fold runs
        if v not in dataset.videos:
            dataset.video(v)  # raises: no such video
        if not dataset.videos[v].labelled:
            raise DataError(dataset.root, f"video {v} is unlabelled: leave-one-video-out tests labelled videos "
                            f"only (labelled: {', '.join(map(str, ids))})")
    for v in (videos or ids):
        yield dataset.video(v), [dataset.video(r) for r in ids if r != v]


def reference_for(dataset: Dataset, video_id: int) -> list[Video]:
    """The reference set of ``carttrack run``: every labelled video except the query."""
    refs = [dataset.video(r) for r in dataset.labelled_ids if r != video_id]
    if not refs:
        raise DataError(dataset.root, f"no labelled video other than {video_id} to use as reference")
    return refs


# --- the cached fold localizer ------------------------------------------------------

@dataclass
class FoldLocalization:
    """One search of one localizer on one fold's query video."""

    measurements: Measurements
    seconds: float                              # wall time of the search (query encoding + search)
    info: dict = field(default_factory=dict)    # the fold's record (fit and search times, sizes, training)
    fresh: bool = True                          # computed by this call, not read from the disk cache


def searches_for(localizer: str) -> tuple[str, ...]:
    """The searches a localizer has: a regressor only ``nn`` (its regression)."""
    return ("nn",) if localizer in REGRESSION_NAMES else ("nn", "tc")


def _mode(localizer: str, how: str) -> str:
    """The file name tag of a search in the measurement cache (``reg`` for a regression)."""
    return "reg" if localizer in REGRESSION_NAMES else how


class FoldLocalizer:
    """The localizations of leave-one-video-out folds, each computed once.

    ``localize(localizer, video, refs, search)`` fits ``localizer`` on ``refs`` (once for
    every search of that fold) and localizes ``video``. In memory the results of the last
    fold are kept. With ``persist`` they are also kept on disk under
    ``CACHE/measurements/<localizer>-<key>/<reference key>-<video key>-<nn|tc|reg>.npz``
    (:func:`carttrack.io.save_measurements`), with a JSON record of the fit (CPU and wall
    time, training time, model and index sizes, selections), keyed by the localizer's
    source and K and by the images and labels of the videos, so later runs and other
    scripts read them instead of refitting (the trained localizers take hours)."""

    def __init__(self, cache_dir: Path | None = None, k: int = 10, seed: int = 0, progress: bool = False,
                 persist: bool = False, **options):
        self.cache_dir = Path(cache_dir) if cache_dir is not None else (default_cache_dir() if persist else None)
        self.k, self.seed, self.progress, self.persist, self.options = int(k), int(seed), progress, persist, options
        self._fold = None   # (localizer, video id, reference ids) of the results below
        self._results: dict[str, FoldLocalization] = {}
        self._fitted = None
        self._keys = VideoKeys()

    def _new(self, name: str):
        return make_localizer(name, self.cache_dir, k=self.k, progress=self.progress, seed=self.seed, **self.options)

    def _paths(self, name: str, loc, video: Video, refs: list[Video]) -> dict[str, Path]:
        key = stable_hash({"localizer": name, "source": loc.source, "k": self.k, "v": 1})
        folder = self.cache_dir / "measurements" / f"{name}-{key}"
        stem = f"{self._keys.reference_key(refs)}-{self._keys.video_key(video)}"
        return {m: folder / f"{stem}-{m}.npz" for m in ("nn", "tc", "reg")} | {"info": folder / f"{stem}.json"}

    def fitted(self, name: str, video: Video, refs: list[Video]):
        """The localizer ``name`` fitted on this fold's ``refs`` (the one the fold's searches
        used, or fitted now: trained models come from the model cache)."""
        fold = (name, video.video_id, tuple(r.video_id for r in refs))
        if fold != self._fold or self._fitted is None:
            if fold != self._fold:
                self._fold, self._results = fold, {}
            self._fitted = self._new(name).fit(refs)
        return self._fitted

    def localize(self, name: str, video: Video, refs: list[Video], how: str = "nn") -> FoldLocalization:
        return self.localize_all(name, video, refs, (how,))[how]

    def localize_all(self, name: str, video: Video, refs: list[Video],
                     searches: tuple[str, ...] | None = None) -> dict[str, FoldLocalization]:
        """Every search in ``searches`` (default: :func:`searches_for`) of ``name`` on this fold;
        one fit serves every search not cached yet."""
        searches = tuple(searches or searches_for(name))
        fold = (name, video.video_id, tuple(r.video_id for r in refs))
        if fold != self._fold:
            self._fold, self._results, self._fitted = fold, {}, None
        loc = None
        paths = None
        if self.persist:
            loc = self._new(name)
            paths = self._paths(name, loc, video, refs)
            info = json.loads(paths["info"].read_text()) if paths["info"].is_file() else {}
            for how in searches:
                p = paths[_mode(name, how)]
                if how not in self._results and info and p.is_file():
                    try:
                        self._results[how] = FoldLocalization(load_measurements(p),
                                                              float(info.get(f"{_mode(name, how)}_wall_s", 0.0)),
                                                              info, fresh=False)
                    except DataError as e:
                        log.warning("%s: recomputing", e)
        missing = [h for h in searches if h not in self._results]
        if missing:
            info = {}
            if self._fitted is None:
                loc = loc or self._new(name)
                t0, w0 = time.process_time(), time.perf_counter()
                loc.fit(refs)
                info.update(_fit_record(loc, video, refs, time.process_time() - t0, time.perf_counter() - w0))
                self._fitted = loc
            loc = self._fitted
            if self.persist and paths["info"].is_file():
                info = {**json.loads(paths["info"].read_text()), **info}
            for how in missing:
                if hasattr(loc, "clear_query_cache"):  # each search's timing includes its query encoding
                    loc.clear_query_cache()
                t0, w0 = time.process_time(), time.perf_counter()
                m = search(loc, video, how)
                mode = _mode(name, how)
                info[f"{mode}_cpu_s"], info[f"{mode}_wall_s"] = time.process_time() - t0, time.perf_counter() - w0
                if self.persist:
                    save_measurements(paths[mode], m)
                self._results[how] = FoldLocalization(m, info[f"{mode}_wall_s"], info)
            if self.persist:
                atomic_write_text(paths["info"], json.dumps(info, indent=1, default=float))
        return {h: self._results[h] for h in searches}


def _fit_record(loc, video: Video, refs: list[Video], cpu_s: float, wall_s: float) -> dict:
    info = {"fit_cpu_s": cpu_s, "fit_wall_s": wall_s, "train_cpu_s": float(getattr(loc, "train_cpu_s", 0.0)),
            "trained_now": bool(getattr(loc, "trained", False)),
            "model_nbytes": int(getattr(loc, "model_nbytes", 0) or 0),
            "index_nbytes": int(loc.index.nbytes) if getattr(loc, "index", None) is not None else 0,
            "n_reference": int(sum(len(v) for v in refs)), "n_test": len(video),
            "reference": [v.video_id for v in refs], "test": video.video_id, "source": loc.source}
    for attr in ("selection", "report"):
        obj = getattr(loc, attr, None) or getattr(getattr(loc, "posenet", None), attr, None)
        if obj:
            info[attr] = json.loads(json.dumps(obj, default=float))
    cov = getattr(loc, "cov", None)
    if cov is not None:
        info["cov"] = np.asarray(cov).tolist()
    return info


# --- the trackers' store context ----------------------------------------------------

def calibration_pairs(localizer_name: str, reference: list[Video], cache_dir, k: int, seed: int = 0,
                      progress: bool = False, geometry=None, odometry=None,
                      localizer_options: dict | None = None) -> list[tuple[Measurements, Video]]:
    """Leave-one-video-out *inside* the reference set: each reference video localized
    against the other reference videos, with its ground truth, for tracker calibration.
    With ``geometry`` (a :class:`carttrack.geometry.service.GeometricVerification`)
    each pair is verified against its own references, the camera calibrated on the
    whole reference set, as the query's measurements will be. With ``odometry`` (a
    :class:`carttrack.geometry.odometry.VisualOdometry`) each pair carries its visual
    odometry, estimated against the other reference videos (as the query's is against
    the reference set), so calibration sees what the query will see.

    With a ``cache_dir`` the pairs' localizations are kept on disk
    (:class:`FoldLocalizer` with ``persist``: keyed by the localizer's source, K and the
    images and labels of the pair's videos), so a later run against the same references
    reads them instead of searching every reference video again. ``localizer_options``
    go to :func:`carttrack.localizers.registry.make_localizer` (the query's localizer's)."""
    pairs = []
    if len(reference) < 2:
        return pairs
    folds = FoldLocalizer(cache_dir, k, seed, progress, persist=cache_dir is not None, **(localizer_options or {}))
    for r in reference:
        others = [o for o in reference if o is not r]
        meas = folds.localize(localizer_name, r, others).measurements
        if geometry is not None:
            meas = geometry.verify(meas, r, others, camera_reference=reference)
        if odometry is not None:
            meas = replace(meas, odometry=odometry.estimate(r, others))
        pairs.append((meas, r))
    return pairs


def store_context(localizer_name: str, reference: list[Video], cache_dir, k: int, seed: int = 0,
                  config_path: Path | None = None, calibrate: bool = True, progress: bool = False,
                  geometry=None, odometry=None, localizer_options: dict | None = None) -> StoreContext:
    """What a tracker knows of the store: the reference poses and, with ``calibrate``, the
    calibration pairs of :func:`calibration_pairs` (``localizer_options``: the localizer's)."""
    return StoreContext(np.concatenate([v.pos_m for v in reference]),
                        np.concatenate([v.heading_rad for v in reference]),
                        calibration_pairs(localizer_name, reference, cache_dir, k, seed, progress, geometry, odometry,
                                          localizer_options)
                        if calibrate else [], config_path, seed, cache_dir)


def make_odometry(cache_dir, config_path: Path | None = None, progress: bool = False, seed: int = 0):
    """The visual odometry between consecutive frames (on by default for every tracker)."""
    from .geometry.odometry import VisualOdometry
    return VisualOdometry.from_file(config_path, cache_dir, progress, seed)


def make_geometry(cache_dir, verify_config: Path | None = None, progress: bool = False, seed: int = 0):
    """The geometric verification (:class:`carttrack.geometry.service.GeometricVerification`)."""
    from .geometry.service import GeometricVerification
    return GeometricVerification.from_file(verify_config, cache_dir, progress, seed)


# --- leave-one-video-out ------------------------------------------------------------

@dataclass
class MethodResult:
    method: str
    video: int
    pe: np.ndarray   # per-frame position errors (m)
    oe: np.ndarray   # per-frame orientation errors (deg)
    seconds: float
    trajectory: Trajectory
    # with a covariance calibration (carttrack.uncertainty): the tracker's own output and the calibration
    raw_trajectory: Trajectory | None = None
    cov_calibration: object | None = None

    @property
    def fps(self) -> float:
        return len(self.pe) / self.seconds if self.seconds > 0 else float("inf")


@dataclass
class Evaluation:
    results: list[MethodResult] = field(default_factory=list)
    lower_bound: dict = field(default_factory=dict)  # alpha -> (pe, oe) pooled over folds
    ref_pos_m: dict = field(default_factory=dict)    # video -> reference positions of its fold
    gt_pos_m: dict = field(default_factory=dict)
    gt_heading_rad: dict = field(default_factory=dict)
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

    def _of(self, method: str, video: int | None) -> list[MethodResult]:
        return [r for r in self.results if r.method == method and (video is None or r.video == video)]

    def stats(self, method: str, video: int | None = None) -> ErrorStats:
        """Statistics of one video (None: every frame of every fold pooled)."""
        rs = self._of(method, video)
        return ErrorStats.from_errors(np.concatenate([r.pe for r in rs]), np.concatenate([r.oe for r in rs]))

    def coverage(self, method: str, video: int | None = None, raw: bool = False):
        """:class:`carttrack.uncertainty.CoverageStats` of one video (None: pooled), or
        None when the method gives no covariance; ``raw``: before the covariance calibration."""
        from .uncertainty import CoverageStats
        n = self.nees(method, video, raw)
        return None if n is None else CoverageStats.from_nees(n)

    def nees(self, method: str, video: int | None = None, raw: bool = False):
        """Per-frame :class:`carttrack.uncertainty.FrameNEES` of one video (None: pooled)."""
        from .uncertainty import FrameNEES
        rs = self._of(method, video)
        trajs = [(r.raw_trajectory if raw and r.raw_trajectory is not None else r.trajectory, r) for r in rs]
        if not rs or any(t.cov is None for t, _ in trajs):
            return None
        return FrameNEES.concat([FrameNEES.of(t, self.gt_pos_m[r.video], self.gt_heading_rad[r.video])
                                 for t, r in trajs])

    def calibrated_covariance(self, method: str) -> bool:
        return any(r.raw_trajectory is not None for r in self._of(method, None))

    def fps(self, method: str, video: int | None = None) -> float:
        rs = self._of(method, video)
        secs = sum(r.seconds for r in rs)
        return sum(len(r.pe) for r in rs) / secs if secs > 0 else float("inf")


def tracker_config_path(config_dir: Path | None, tracker: str) -> Path | None:
    """``config_dir``'s file for ``tracker`` (fixedlag reads smoother.toml, as everywhere), or None
    when there is no folder, no such file, or the tracker has no config."""
    if config_dir is None or tracker not in CONFIG_FILES:
        return None
    p = Path(config_dir) / CONFIG_FILES[tracker]
    return p if p.is_file() else None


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


def _validation_run(folds, name: str, video: Video, refs: list[Video]):
    """The validation run of the fold's fitted localizer ``name`` (None if it has none)."""
    fitted = folds.fitted(name, video, refs)
    return fitted.validation_run() if hasattr(fitted, "validation_run") else None


def evaluate_lovo(dataset: Dataset, localizers=("cnn",), trackers=("none", "tc"), k: int = 10,
                  cache_dir: Path | None = None, seed: int = 0, videos: list[int] | None = None,
                  config_dir: Path | None = None, progress: bool = False, calibrate: bool | None = None,
                  fold_localizer: FoldLocalizer | None = None, verify=None, verify_config: Path | None = None,
                  geometry=None, odometry=None, visual_odometry=None,
                  odometry_config: Path | None = None, calibrate_covariance: bool = True) -> Evaluation:
    """Every method ``(localizer, --tracker option)`` (:meth:`Method.from_option`: ``tc`` is
    the temporal-constraint search) on every fold.

    ``calibrate``: None = the policy of :func:`carttrack.methods.calibrates` (the same as
    ``run``'s); True or False forces calibration pairs on or off for every localizer (off:
    the config's default measurement scales). A method that does not apply (``tc`` on a
    regressor) is skipped up front and listed in ``Evaluation.skipped``.

    ``fold_localizer``: where the fold localizations come from (default: a
    :class:`FoldLocalizer` in memory; pass one with ``persist=True`` to reuse those a
    benchmark keeps on disk).

    ``verify`` (see :func:`verify_modes`): geometric verification of the retrieval
    candidates, of the query's and of every calibration pair's, with the camera
    calibrated on the fold's reference videos; ``verify_config`` its TOML, or a ready
    ``geometry`` (:class:`carttrack.geometry.service.GeometricVerification`, shared, so
    its timings can be read afterwards). With ``"both"`` the verified methods are named
    ``LOCALIZER+verify[+TRACKER]``.

    ``odometry`` (see :func:`odometry_modes`): visual odometry between consecutive frames
    for the trackers (of the query and of every calibration pair), on by default;
    ``visual_odometry`` a ready :class:`carttrack.geometry.odometry.VisualOdometry`
    (default: built from ``odometry_config``, a TOML, or the defaults). With ``"both"``
    the trackers run without and with it on the same measurements, the latter named
    ``...+odom+TRACKER``; methods that do not track are listed once.

    ``calibrate_covariance``: every tracker's output covariance goes through a
    :class:`carttrack.uncertainty.CovarianceCalibration` fitted on the fold's calibration
    pairs (the reference videos only; :func:`carttrack.uncertainty.fit_covariance_calibration`);
    the tracker's own trajectory is kept in ``MethodResult.raw_trajectory``. Its time
    is not in ``MethodResult.seconds``."""
    ev = Evaluation()
    plan: dict[str, list[Method]] = {}
    for lname in localizers:
        plan[lname] = []
        for option in trackers:
            method = Method.from_option(lname, option)
            why = method.not_applicable()
            if why is None:
                plan[lname].append(method)
            else:
                ev.skipped.append(f"{method.name()}: skipped, {why}")
                log.warning("%s", ev.skipped[-1])
        if any(m.tracks for m in plan[lname]):
            ev.notes.append(calibration_note(lname, calibrate))
    for tname in dict.fromkeys(m.tracker for ms in plan.values() for m in ms):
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
    needs_odometry = any(odo_modes) and any(m.tracks for ms in plan.values() for m in ms)
    if visual_odometry is None and needs_odometry:
        visual_odometry = make_odometry(cache_dir, odometry_config, progress, seed)
    folds = fold_localizer or FoldLocalizer(cache_dir, k, seed, progress)
    for video, refs in lovo_folds(dataset, videos):
        vo_query = visual_odometry.estimate(video, refs) if needs_odometry else None
        ev.ref_pos_m[video.video_id] = np.concatenate([r.pos_m for r in refs])
        ev.gt_pos_m[video.video_id] = video.pos_m
        ev.gt_heading_rad[video.video_id] = video.heading_rad
        lb = lower_bound_errors(video.pos_m, video.heading_rad, ev.ref_pos_m[video.video_id],
                                np.concatenate([r.heading_rad for r in refs]))
        for a, (pe, oe) in lb.items():
            old = ev.lower_bound.get(a)
            ev.lower_bound[a] = (pe, oe) if old is None else (np.concatenate([old[0], pe]), np.concatenate([old[1], oe]))
        for lname, verified in runs:
            searched = folds.localize_all(lname, video, refs, tuple(dict.fromkeys(m.search for m in plan[lname])))
            if verified:
                searched = {h: FoldLocalization(geometry.verify(f.measurements, video, refs), f.seconds, f.info,
                                                f.fresh) for h, f in searched.items()}
            label = f"{lname}+verify" if verified and verify == "both" else lname
            ctx = None
            for odo in odo_modes:
                for method in plan[lname]:
                    if not method.tracks and odo != odo_modes[0]:
                        continue  # it does not use odometry: listed once
                    fold = searched[method.search]
                    if not method.tracks:
                        traj, secs = fold.measurements.best(), fold.seconds
                    else:
                        if ctx is None:  # calibration pairs with odometry (dropped again when it is off)
                            ctx = store_context(lname, refs, cache_dir, k, seed, calibrate=calibrates(lname, calibrate),
                                                progress=progress, geometry=geometry if verified else None,
                                                odometry=visual_odometry if needs_odometry else None)
                        tctx = ctx if odo else replace(ctx, calibration=[(replace(m, odometry=None), v)
                                                                         for m, v in ctx.calibration])
                        tctx.config_path = tracker_config_path(config_dir, method.tracker)
                        tracker = make_tracker(method.tracker, tctx)
                        meas = replace(fold.measurements, odometry=vo_query if odo else None)
                        t0 = time.perf_counter()
                        traj = tracker.track(meas)
                        secs = time.perf_counter() - t0
                    raw, cal = None, None
                    if method.tracks and calibrate_covariance and traj.cov is not None:
                        from .uncertainty import calibrate_trajectory
                        validation = None  # a regressor's one free run, made only if calibrate_trajectory asks
                        if lname in REGRESSION_NAMES and hasattr(folds, "fitted"):  # (a fake fold may have none)
                            validation = partial(_validation_run, folds, lname, video, refs)
                        raw, traj, cal = calibrate_trajectory(method.tracker, tctx, traj, cache_dir, meas, validation,
                                                              visual_odometry if odo else None)
                    pe, oe = frame_errors(traj, video)
                    mlabel = f"{label}+odom" if odo and odometry == "both" and method.tracks else label
                    r = MethodResult(method.name(mlabel), video.video_id, pe, oe, secs, traj, raw, cal)
                    if cal is not None:
                        ev.notes.append(f"video {video.video_id} {r.method}: covariance calibration {cal.summary()}")
                    ev.results.append(r)
                    log.info("video %d %s: pe_mean=%.3f oe_mean=%.2f (%.0f frames/s)", video.video_id, r.method,
                             pe.mean(), oe.mean(), r.fps)
    return ev
