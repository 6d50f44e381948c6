"""Geometric verification as one step of the pipeline: local features, the camera
calibrated on the reference videos, and the verifier, shared by every fold and every
calibration pair of a run (pairs of images are verified once).

>>> geo = GeometricVerification(load_config("verify"), cache_dir)
>>> verified = geo.verify(measurements, query_video, reference_videos)
"""
from __future__ import annotations

import logging
from pathlib import Path

from ..cache import stable_hash
from ..config import VerifyConfig, load_config
from ..measurement import Measurements
from .calibrate import calibrate_camera
from .camera import PinholeCamera
from .local_features import LocalFeatureStore, SiftExtractor
from .verification import Verifier

log = logging.getLogger(__name__)


class GeometricVerification:
    """Verifies retrieval candidates against the reference images (see
    :mod:`carttrack.geometry.verification`). The camera is calibrated once per
    reference set (:mod:`carttrack.geometry.calibrate`) unless the config fixes it."""

    def __init__(self, cfg: VerifyConfig | None = None, cache_dir: Path | None = None, progress: bool = False,
                 seed: int = 0):
        self.cfg = cfg if cfg is not None else VerifyConfig()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.store = LocalFeatureStore(SiftExtractor(self.cfg.local_features), self.cache_dir, progress)
        self.seed = seed
        self._cameras: dict[str, PinholeCamera] = {}
        self._verifiers: dict[tuple, Verifier] = {}

    @classmethod
    def from_file(cls, path: Path | None, cache_dir: Path | None = None, progress: bool = False,
                  seed: int = 0) -> "GeometricVerification":
        return cls(load_config("verify", path), cache_dir, progress, seed)

    def camera(self, reference) -> PinholeCamera:
        """The camera calibrated on ``reference`` (labelled videos), memoised per set."""
        key = stable_hash([[v.video_id, len(v), v.names[0] if len(v) else ""] for v in reference])
        if key not in self._cameras:
            self._cameras[key] = calibrate_camera(reference, self.store, self.cfg.camera, self.cfg.verify,
                                                  self.cache_dir, self.seed)
        return self._cameras[key]

    def verifier(self, camera: PinholeCamera) -> Verifier:
        key = (round(camera.focal_px, 6), camera.principal_px, camera.size_wh)
        if key not in self._verifiers:
            self._verifiers[key] = Verifier(self.cfg.verify, camera, self.cache_dir, self.store.extractor.params)
        v = self._verifiers[key]
        if v.camera != camera:  # same intrinsics, other signs: the pair results are shared
            v = Verifier(self.cfg.verify, camera, self.cache_dir, self.store.extractor.params)
            v._memo = self._verifiers[key]._memo
            v.timing = self._verifiers[key].timing
        return v

    def verify(self, meas: Measurements, video, reference, camera_reference=None) -> Measurements:
        """``meas`` of ``video`` (retrieval over ``reference``, in the index's order)
        verified. ``camera_reference`` (default ``reference``) calibrates the camera."""
        if meas.ref_index is None:
            raise ValueError(f"{meas.source}: verification needs retrieval candidates (Measurements.ref_index)")
        cam = self.camera(camera_reference if camera_reference is not None else reference)
        refs = self.store.videos_features(reference)
        if meas.k and len(meas) and int(meas.ref_index.max()) >= len(refs):
            raise ValueError("Measurements.ref_index points beyond the reference images")
        out = self.verifier(cam).verify(meas, self.store.video_features(video), refs)
        ev = out.evidence
        log.info("video %s: %d frames verified, %.1f%% with a verified candidate, %.1f%% refined from bearings",
                 getattr(video, "video_id", "?"), len(out), 100 * ev.verified.any(axis=1).mean() if len(out) else 0,
                 100 * ev.refined.mean() if len(out) else 0)
        return out

    @property
    def timing(self) -> dict:
        tot: dict[str, float] = {}
        seen = set()
        for v in self._verifiers.values():
            if id(v.timing) in seen:
                continue
            seen.add(id(v.timing))
            for a, b in v.timing.items():
                tot[a] = tot.get(a, 0.0) + b
        return tot
