"""One video end to end (``carttrack run``): localize it against the other labelled
videos, verify the retrieval candidates geometrically (on by default for the retrieval
localizers), then track it."""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from .data import Dataset, Video
from .localizers.registry import make_localizer
from .measurement import Measurements, Trajectory
from .methods import Method, calibrates, search, verify_default
from .protocol import make_geometry, make_odometry, reference_for, store_context
from .trackers import make_tracker

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    video: Video
    measurements: Measurements
    trajectory: Trajectory
    reference: list[Video]
    raw_trajectory: Trajectory | None = None   # the tracker's own output, before the covariance calibration
    cov_calibration: object | None = None      # carttrack.uncertainty.CovarianceCalibration, when fitted


def run_video(dataset: Dataset, video_id: int, localizer: str = "cnn", tracker: str = "none", k: int = 10,
              cache_dir: Path | None = None, seed: int = 0, config_path: Path | None = None,
              progress: bool = False, verify: bool | None = None, verify_config: Path | None = None,
              odometry: bool = True, odometry_config: Path | None = None,
              calibrate_covariance: bool = True, cnn_precision: str = "float32") -> RunResult:
    """``tracker``: a ``--tracker`` option (a tracker name, or ``tc``: the temporal-constraint
    search, see :mod:`carttrack.methods`); ``verify``: geometric verification of the
    candidates (None: on for the retrieval localizers); ``verify_config``: its TOML
    (default: the ``VerifyConfig`` defaults, mirrored by ``configs/verify.toml``).
    ``odometry``: visual odometry between consecutive frames for the tracker, of the
    query and of every calibration pair (on by default; not computed without a
    tracker); ``odometry_config``: its TOML (default: ``configs/odometry.toml``'s values).
    ``calibrate_covariance``: the tracker's covariance goes through a
    :class:`carttrack.uncertainty.CovarianceCalibration` fitted on the calibration pairs
    (the reference videos only; see :func:`carttrack.uncertainty.calibrate_trajectory`),
    or for a regressor on its validation video (:func:`carttrack.uncertainty.fit_validation_calibration`).
    ``cnn_precision``: ``"int8"`` runs localizer ``cnn``'s network quantized to int8
    (:class:`carttrack.features.EfficientNetLite0`), calibrated on
    :func:`carttrack.quantize.calibration_sample` of the reference videos' frames (images
    only), for the query and the calibration pairs alike."""
    method = Method.from_option(localizer, tracker)
    video = dataset.video(video_id)
    reference = reference_for(dataset, video_id)
    geometry = make_geometry(cache_dir, verify_config, progress, seed) if verify_default(localizer, verify) else None
    options = {}
    if cnn_precision != "float32":
        if localizer != "cnn":
            raise ValueError(f"cnn_precision {cnn_precision} is for localizer cnn only (got {localizer})")
        from .quantize import calibration_sample
        options = {"precision": cnn_precision,
                   "calibration": calibration_sample([p for r in reference for p in r.image_paths])}
    loc = make_localizer(localizer, cache_dir, k=k, progress=progress, seed=seed, **options)
    loc.fit(reference)
    meas = search(loc, video, method.search)
    if geometry is not None:
        meas = geometry.verify(meas, video, reference)
    ctx = None
    vo = make_odometry(cache_dir, odometry_config, progress, seed) if odometry and method.tracks else None
    if vo is not None:
        meas = replace(meas, odometry=vo.estimate(video, reference))
    if method.tracks:
        # calibration pairs refit the localizer on every sub-reference set: cheap for the
        # retrieval CNN (cached features), hours for the trained localizers, which therefore
        # run the trackers with their config's default measurement scales
        calibrate = calibrates(localizer)
        if not calibrate:
            log.warning("tracker %s on localizer %s: default measurement scales (no calibration refits)",
                        tracker, localizer)
        ctx = store_context(localizer, reference, cache_dir, k, seed, config_path, calibrate=calibrate,
                            progress=progress, geometry=geometry, odometry=vo, localizer_options=options)
    traj = make_tracker(method.tracker, ctx).track(meas)
    raw, cal = None, None
    if method.tracks and calibrate_covariance:
        from .uncertainty import calibrate_trajectory
        validation = getattr(loc, "validation_run", None)  # a regressor's one free run, made only if asked
        raw, traj, cal = calibrate_trajectory(method.tracker, ctx, traj, cache_dir, meas, validation, vo)
    return RunResult(video, meas, traj, reference, raw, cal)
