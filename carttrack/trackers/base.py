"""The tracker interface and the trivial tracker.

A tracker is built once per store (per evaluation fold) from a :class:`StoreContext`:
the reference poses (the store's map: where carts have been) and calibration pairs
(measurements of reference videos localized against the other reference videos,
with their ground truth) from which measurement scales are learned. It then turns any
number of measurement sequences into trajectories with ``track``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from ..data import Video
from ..measurement import Measurements, Trajectory


@dataclass
class StoreContext:
    """What a tracker may know about the store before it sees the query video."""

    ref_pos_m: np.ndarray            # (M, 2) reference positions (the walkable area)
    ref_heading_rad: np.ndarray      # (M,)
    calibration: list[tuple[Measurements, Video]] = field(default_factory=list)
    config_path: Path | None = None  # overrides the tracker's default config file
    seed: int = 0
    cache_dir: Path | None = None    # keeps the measurement model's fit on disk (None: fitted in every process)


class Tracker(Protocol):
    name: str

    def track(self, measurements: Measurements) -> Trajectory: ...


class TopOneTracker:
    """No tracking: the localizer's rank-0 candidate for every frame."""

    name = "none"

    def track(self, measurements: Measurements) -> Trajectory:
        return measurements.best()


TRACKER_NAMES = ("none", "pf", "smoother", "fixedlag", "ukf")


def make_tracker(name: str, context: StoreContext | None = None) -> Tracker:
    """Build a tracker by name (the 4 m temporal constraint is a search of the localizer,
    not a tracker: see :mod:`carttrack.methods`).

    * ``pf``: online particle filter (:mod:`carttrack.trackers.pf`);
    * ``smoother``: offline gtsam Pose2 smoother initialised from the particle filter
      (:mod:`carttrack.trackers.smoother`);
    * ``fixedlag``: gtsam fixed-lag smoother for near-online use (same module);
    * ``ukf``: unscented Kalman filter with Mahalanobis gating (:mod:`carttrack.trackers.ukf`).

    The config comes from ``context.config_path`` when set, else the defaults (which
    ``configs/NAME.toml`` mirror; fixedlag reads smoother's). The measurement model is
    calibrated on ``context.calibration``; the map prior comes from ``context.ref_pos_m``.
    A missing context means no map, no calibration (config defaults) and seed 0.

    Each tracker is a composition of injected parts, assembled here: the motion model
    (:class:`~carttrack.trackers.motion.CartMotionModel`, odometry as its input), the
    measurement model, the map prior, and for the particle filter its initiator
    (:class:`~carttrack.trackers.initiator.CandidateInitiator`; its resampler is
    :class:`~carttrack.trackers.resampler.SystematicResampler`, seeded per run), for the
    smoothers their start (:class:`~carttrack.trackers.smoother.PFSequenceStart`: the
    particle filter above and the Viterbi candidate sequence).
    """
    if name == "none":
        return TopOneTracker()
    if name not in TRACKER_NAMES:
        raise ValueError(f"unknown tracker {name!r}; choose from {', '.join(TRACKER_NAMES)}")
    from ..config import MapConfig, load_config
    from .common import build_map, build_model
    from .motion import CartMotionModel

    cfg = load_config(name, context.config_path if context is not None else None)
    if name == "fixedlag" and cfg.smoother.motion_prior != "between":
        from ..errors import ConfigError
        raise ConfigError(f"{context.config_path}: key 'smoother.motion_prior' = {cfg.smoother.motion_prior!r} is not "
                          "supported by the tracker 'fixedlag' (only 'between'; the tracker 'smoother' has it)")
    seed = context.seed if context is not None else 0
    if name == "ukf":
        from .ukf import UKFTracker
        store_map = build_map(context, MapConfig())  # only for the outlier floor's walkable area
        return UKFTracker(cfg, build_model(context, cfg.measurement, store_map), seed=seed,
                          motion=CartMotionModel(cfg.motion))
    map_prior = build_map(context, cfg.map)
    model = build_model(context, cfg.measurement, map_prior)
    from .initiator import CandidateInitiator
    from .pf import ParticleFilter
    pf = ParticleFilter(cfg, model, map_prior, seed=seed, motion=CartMotionModel(cfg.motion),
                        initiator=CandidateInitiator(cfg.pf, cfg.motion, map_prior))
    if name == "pf":
        return pf
    import math

    from .fixedlag import FixedLagSmootherTracker
    from .smoother import PFSequenceStart, SmootherTracker
    cls = SmootherTracker if name == "smoother" else FixedLagSmootherTracker
    return cls(cfg, model, map_prior, seed=seed,
               motion=CartMotionModel(cfg.motion, math.radians(cfg.smoother.min_heading_sigma_deg)),
               start=PFSequenceStart(pf, cfg, model.log_floor_density))
