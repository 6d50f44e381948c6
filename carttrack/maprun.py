"""Running videos against a loaded store map (:mod:`carttrack.storemap`): the same
localization, verification, visual odometry and tracker calibration as a run on the
dataset (:func:`carttrack.run.run_video`), from the map's parts alone; and the
plausibility figures of a run on unlabelled footage."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .cache import stable_hash
from .data import Video
from .errors import CarttrackError, DataError
from .measurement import Measurements, Trajectory
from .run import RunResult
from .storemap import StoreMap, visual_odometry_from_map

log = logging.getLogger(__name__)


class MapRunner:
    """Localizes videos against a loaded :class:`StoreMap`, as ``run_video`` does
    against a dataset: the same index, the same verification (the map's camera and
    reference local features) and the same tracker calibration. Built once per map
    (a batch worker holds one)."""

    def __init__(self, smap: StoreMap, cache_dir: Path | None = None, seed: int = 0, progress: bool = False,
                 threads: int | None = None, verify: bool | None = None, verify_config: Path | None = None,
                 k: int | None = None, odometry: bool = True, calibrate_covariance: bool = True):
        from .config import load_config
        from .features import EfficientNetLite0, FeatureStore
        from .localizers.retrieval import RetrievalLocalizer
        self.map = smap
        self.calibrate_covariance = bool(calibrate_covariance)  # on the map's calibration pairs (carttrack.uncertainty)
        where = smap.path or "<store map>"
        if k is not None and k != smap.k:
            raise CarttrackError(f"--k {k}: the store map {where} was built with k={smap.k} candidates per frame "
                                 "(its calibration pairs too); rebuild the map with --k to change it")
        if verify is not None and bool(verify) != smap.verify:
            raise CarttrackError(f"the store map {where} was built with verification "
                                 f"{'on' if smap.verify else 'off'}; "
                                 f"{'--no-verify' if not verify else 'verification'} needs a map built "
                                 f"{'with --no-verify' if not verify else 'without --no-verify'}")
        self.verify_cfg = smap.verify_config()
        if verify_config is not None:
            from .config import config_hash
            given = load_config("verify", verify_config)
            if config_hash(given) != config_hash(self.verify_cfg):
                raise CarttrackError(f"--verify-config {verify_config} differs from the config the store map {where} "
                                     "was built with; rebuild the map with it (or leave the option out)")
        meta = smap.components["index"].meta
        self.cache_dir = cache_dir
        self.seed = seed
        extractor = EfficientNetLite0(threads=threads, cache_dir=cache_dir)
        if stable_hash(extractor.params) != stable_hash(meta["extractor"]["params"]):
            raise DataError(where, "the store map's index was built with other CNN descriptors "
                            f"({meta['extractor']['name']} {stable_hash(meta['extractor']['params'])}) than this "
                            f"carttrack computes ({stable_hash(extractor.params)}): rebuild the map")
        store = FeatureStore(extractor, cache_dir, progress)
        self.localizer = RetrievalLocalizer(store, k=smap.k, name=meta["localizer"], index=meta["spec"], seed=seed)
        self.localizer.index = smap.retrieval_index()
        if self.localizer.source != meta["source"]:
            raise DataError(where, f"the store map's index source {meta['source']} is not this localizer's "
                            f"{self.localizer.source}: rebuild the map")
        self.camera = smap.camera()
        self.ref_features = smap.local_features()
        self.pairs = smap.calibration_pairs()
        self.odometry = visual_odometry_from_map(smap, cache_dir, progress, seed) if odometry else None
        if odometry and self.odometry is None:
            log.warning("store map %s has no odometry component: tracking without visual odometry "
                        "(rebuild the map to add it)", where)
        if self.odometry is None:  # as a run on the dataset with --no-odometry: no pair carries odometry
            from dataclasses import replace
            self.pairs = [(replace(m, odometry=None), v) for m, v in self.pairs]
        self.geometry = None
        if smap.verify:
            from .geometry.service import GeometricVerification
            self.geometry = GeometricVerification(self.verify_cfg, cache_dir, progress, seed)
            lf_meta = smap.components["local_features"].meta.get("extractor")
            if stable_hash(lf_meta) != stable_hash(self.geometry.store.extractor.params):
                raise DataError(where, "the store map's local features were extracted with other SIFT settings "
                                "than its verify config gives: damaged or foreign map")

    def warm_up(self, tracker: str = "smoother", config_path: Path | None = None) -> None:
        """Do the one-time work of a first run now (the CNN's ONNX session, the tracker's
        imports), so that a worker's per-video time is the video's."""
        self.localizer.store.extractor.session()
        if tracker not in ("none", "tc"):  # tc: the temporal-constraint search, untracked
            from .trackers import make_tracker
            make_tracker(tracker, self.context(config_path))  # also fits the measurement model (memoised)

    def _verify(self, meas: Measurements, video: Video) -> Measurements:
        query = self.geometry.store.video_features(video)
        return self.geometry.verifier(self.camera).verify(meas, query, self.ref_features)

    def context(self, config_path: Path | None = None):
        from .trackers import StoreContext
        return StoreContext(self.map.ref_pos_m, self.map.ref_heading_rad, self.pairs, config_path, self.seed)

    def run(self, video: Video, tracker: str = "smoother", config_path: Path | None = None) -> RunResult:
        """``tracker``: a ``--tracker`` option (a tracker, or ``tc``: the temporal-constraint
        search), as :func:`carttrack.run.run_video` takes it."""
        from .methods import Method, search
        from .trackers import make_tracker
        method = Method.from_option(self.map.components["index"].meta["localizer"], tracker)
        meas = search(self.localizer, video, method.search)
        if self.geometry is not None:
            meas = self._verify(meas, video)
        if self.odometry is not None and method.tracks:
            from dataclasses import replace
            meas = replace(meas, odometry=self.odometry.estimate(video, self.map.reference))
        ctx = self.context(config_path) if method.tracks else None
        traj = make_tracker(method.tracker, ctx).track(meas)
        raw, cal = None, None
        if method.tracks and self.calibrate_covariance:
            from .uncertainty import calibrate_trajectory
            raw, traj, cal = calibrate_trajectory(method.tracker, ctx, traj, self.cache_dir, meas)
        return RunResult(video, meas, traj, self.map.reference, raw, cal)


def plausibility(traj: Trajectory, ref_pos_m: np.ndarray, max_speed_mps: float = 2.0) -> dict:
    """Share of steps faster than ``max_speed_mps`` and share of frames off the store
    map (the map prior's walkable area from the reference poses, default MapConfig)."""
    from .trackers.map_prior import MapPrior
    from .metrics import implausible_speed_fraction
    prior = MapPrior.from_poses(ref_pos_m)
    off = prior.log_prob(traj.pos_m) < np.log(0.5) if len(traj) else np.zeros(0, bool)
    return {"fast_step_share": implausible_speed_fraction(traj, max_speed_mps),
            "off_map_share": float(np.mean(off)) if len(off) else 0.0}
