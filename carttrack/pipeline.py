"""End-to-end: localize a video against the other labelled videos, verify the
retrieval candidates geometrically (on by default for the retrieval localizers), then
track it."""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .data import Dataset, Video
from .evaluation import reference_for
from .localizers.registry import RETRIEVAL_NAMES, make_localizer
from .measurement import Measurements, Trajectory
from .trackers import StoreContext, make_tracker

log = logging.getLogger(__name__)


CALIBRATED_LOCALIZERS = ("cnn",)


def verify_default(localizer: str, verify: bool | None) -> bool:
    """Verification is on by default for the retrieval localizers, and only possible there."""
    if verify is None:
        return localizer in RETRIEVAL_NAMES
    if verify and localizer not in RETRIEVAL_NAMES:
        raise ValueError(f"geometric verification needs a retrieval localizer ({', '.join(RETRIEVAL_NAMES)}), "
                         f"not {localizer!r}")
    return bool(verify)


@dataclass
class RunResult:
    video: Video
    measurements: Measurements
    trajectory: Trajectory
    reference: list[Video]


def calibration_pairs(localizer_name: str, reference: list[Video], cache_dir, k: int, seed: int = 0,
                      progress: bool = False, geometry=None, odometry=None) -> list[tuple[Measurements, Video]]:
    """Leave-one-video-out *inside* the reference set: each reference video localized
    against the other reference videos, with its ground truth, for tracker calibration.
    With ``geometry`` (a :class:`carttrack.geometry.service.GeometricVerification`)
    each pair is verified against its own references, the camera calibrated on the
    whole reference set, as the query's measurements will be. With ``odometry`` (a
    :class:`carttrack.geometry.odometry.VisualOdometry`) each pair carries its visual
    odometry, estimated against the other reference videos (as the query's is against
    the reference set), so calibration sees what the query will see."""
    pairs = []
    if len(reference) < 2:
        return pairs
    for r in reference:
        others = [o for o in reference if o is not r]
        loc = make_localizer(localizer_name, cache_dir, k=k, progress=progress, seed=seed)
        loc.fit(others)
        meas = loc.localize(r)
        if geometry is not None:
            meas = geometry.verify(meas, r, others, camera_reference=reference)
        if odometry is not None:
            meas = replace(meas, odometry=odometry.estimate(r, others))
        pairs.append((meas, r))
    return pairs


def store_context(localizer_name: str, reference: list[Video], cache_dir, k: int, seed: int = 0,
                  config_path: Path | None = None, calibrate: bool = True, progress: bool = False,
                  geometry=None, odometry=None) -> StoreContext:
    return StoreContext(np.concatenate([v.pos_m for v in reference]),
                        np.concatenate([v.heading_rad for v in reference]),
                        calibration_pairs(localizer_name, reference, cache_dir, k, seed, progress, geometry, odometry)
                        if calibrate else [], config_path, seed)


def make_odometry(cache_dir, config_path: Path | None = None, progress: bool = False, seed: int = 0):
    """The visual odometry between consecutive frames (on by default for every tracker)."""
    from .geometry.odometry import VisualOdometry
    return VisualOdometry.from_file(config_path, cache_dir, progress, seed)


def make_geometry(cache_dir, verify_config: Path | None = None, progress: bool = False, seed: int = 0):
    from .geometry.service import GeometricVerification
    return GeometricVerification.from_file(verify_config, cache_dir, progress, seed)


def run_video(dataset: Dataset, video_id: int, localizer: str = "cnn", tracker: str = "none", k: int = 10,
              cache_dir: Path | None = None, seed: int = 0, config_path: Path | None = None,
              progress: bool = False, verify: bool | None = None, verify_config: Path | None = None,
              odometry: bool = True, odometry_config: Path | None = None) -> RunResult:
    """``verify``: geometric verification of the candidates (None: on for the retrieval
    localizers); ``verify_config``: its TOML (default: the ``VerifyConfig`` defaults,
    mirrored by ``configs/verify.toml``). ``odometry``: visual odometry between
    consecutive frames for the tracker (on by default; not computed for ``none`` and
    ``tc``, which do not use it); ``odometry_config``: its TOML (default: the
    ``OdometryConfig`` defaults, mirrored by ``configs/odometry.toml``)."""
    video = dataset.video(video_id)
    reference = reference_for(dataset, video_id)
    geometry = make_geometry(cache_dir, verify_config, progress, seed) if verify_default(localizer, verify) else None
    loc = make_localizer(localizer, cache_dir, k=k, progress=progress, seed=seed)
    loc.fit(reference)
    if tracker == "tc":
        meas = loc.localize_tc(video)
        if geometry is not None:
            meas = geometry.verify(meas, video, reference)
        return RunResult(video, meas, meas.best(), reference)
    meas = loc.localize(video)
    if geometry is not None:
        meas = geometry.verify(meas, video, reference)
    ctx = None
    vo = make_odometry(cache_dir, odometry_config, progress, seed) if odometry and tracker != "none" else None
    if vo is not None:
        meas = replace(meas, odometry=vo.estimate(video, reference))
    if tracker != "none":
        # calibration pairs refit the localizer on every sub-reference set: cheap for the
        # retrieval CNN (cached features), hours for the trained localizers, which therefore
        # run the trackers with their config's default measurement scales
        calibrate = localizer in CALIBRATED_LOCALIZERS
        if not calibrate:
            log.warning("tracker %s on localizer %s: default measurement scales (no calibration refits)",
                        tracker, localizer)
        ctx = store_context(localizer, reference, cache_dir, k, seed, config_path, calibrate=calibrate,
                            progress=progress, geometry=geometry, odometry=vo)
    traj = make_tracker(tracker, ctx).track(meas)
    return RunResult(video, meas, traj, reference)
