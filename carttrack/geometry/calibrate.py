"""Calibrate the camera model on labelled reference videos.

Frame pairs 1 to 4 frames apart within a reference video (both labelled, at most
``MAX_DT_S`` apart, at most ``MAX_STEP_M`` and ``MAX_TURN_DEG`` between them) are
matched once; then

* ``yaw_sign`` is the sign of the correlation between the raw camera yaw and the
  labelled heading change;
* ``focal_px`` minimises the median absolute error between ``yaw_sign * raw yaw`` and
  the labelled heading change over a grid from ``focal_min_px`` to ``focal_max_px``
  (then a finer grid around the best);
* ``lateral_sign`` minimises the median error between the floor bearing of the later
  frame seen from the earlier one and the labelled direction of the displacement, on
  pairs with a bearing and at least ``MIN_STEP_M`` apart.

The result is a :class:`~carttrack.geometry.camera.PinholeCamera` whose ``info``
records the pairs used and the residual errors. Cached (content-keyed by the
reference images' local features and the settings) under ``CACHE/camera``.
"""
from __future__ import annotations

import json
import logging
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from ..angles import wrap_rad
from ..cache import atomic_write_text, stable_hash
from ..config import CameraSection, VerifySection
from .camera import PinholeCamera
from .local_features import LocalFeatureStore
from ..threads import one_blas_thread
from .verification import ratio_matches, root_sift, two_view

log = logging.getLogger(__name__)

MAX_DT_S = 1.5
MAX_STEP_M = 1.5
MAX_TURN_DEG = 25.0
MIN_STEP_M = 0.15
MIN_PAIRS = 10


def camera_from_config(cfg: CameraSection) -> PinholeCamera:
    return PinholeCamera(focal_px=cfg.focal_px, yaw_sign=cfg.yaw_sign, lateral_sign=cfg.lateral_sign)


def sample_pairs(videos, n_pairs: int, seed: int = 0) -> list[tuple[int, int, int]]:
    """(video position in ``videos``, earlier frame, later frame) of usable pairs, evenly sampled."""
    cands = []
    for vi, v in enumerate(videos):
        if not v.labelled or len(v) < 2:
            continue
        for off in (1, 2, 3, 4):
            a = np.arange(len(v) - off)
            b = a + off
            dt = v.t_s[b] - v.t_s[a]
            step = np.linalg.norm(v.pos_m[b] - v.pos_m[a], axis=1)
            turn = np.abs(wrap_rad(v.heading_rad[b] - v.heading_rad[a]))
            ok = (dt > 0) & (dt <= MAX_DT_S) & (step <= MAX_STEP_M) & (turn <= np.radians(MAX_TURN_DEG))
            cands += [(vi, int(x), int(y)) for x, y in zip(a[ok], b[ok])]
    if len(cands) <= n_pairs:
        return cands
    rng = np.random.default_rng(seed)
    return [cands[i] for i in sorted(rng.choice(len(cands), n_pairs, replace=False))]


def calibrate_camera(videos, store: LocalFeatureStore, cam_cfg: CameraSection, ver_cfg: VerifySection,
                     cache_dir: Path | None = None, seed: int = 0) -> PinholeCamera:
    """The camera model fitted on ``videos`` (labelled); the config's camera when
    ``cam_cfg.calibrate`` is off or too few pairs verify."""
    base = camera_from_config(cam_cfg)
    if not cam_cfg.calibrate:
        return base.with_(info={"calibrated": False, "reason": "camera.calibrate = false"})
    sets = [store.video_features(v) for v in videos]
    path = None
    if cache_dir is not None:
        key = stable_hash({"cam": asdict(cam_cfg), "ver": asdict(ver_cfg), "seed": seed,
                           "features": store.extractor.params,
                           "videos": [[v.video_id, stable_hash(list(v.names)),
                                       stable_hash(np.round(v.pos_m, 4).tolist())]
                                      for v in videos],
                           "sets": [stable_hash([int(s.offsets[-1]), s.keypoints_px[:50].tolist()]) for s in sets]})
        path = Path(cache_dir) / "camera" / f"{key}.json"
        if path.is_file():
            try:
                d = json.loads(path.read_text())
                return replace(base, focal_px=d["focal_px"], yaw_sign=d["yaw_sign"], lateral_sign=d["lateral_sign"],
                               calibrated=True, info=d["info"])
            except (OSError, ValueError, KeyError):
                log.warning("unreadable camera calibration %s: recomputing", path)
    pairs = sample_pairs(videos, cam_cfg.calibration_pairs, seed)
    matched = []
    with one_blas_thread():
        for vi, a, b in pairs:
            ka, da = sets[vi].get(a)
            kb, db = sets[vi].get(b)
            if len(ka) < ver_cfg.min_matches or len(kb) < ver_cfg.min_matches:
                continue
            iq, ir = ratio_matches(root_sift(db) @ root_sift(da).T, ver_cfg.ratio)
            if len(iq) >= ver_cfg.min_matches:
                v = videos[vi]
                matched.append((ka[ir], kb[iq], float(wrap_rad(v.heading_rad[b] - v.heading_rad[a])),
                                v.pos_m[b] - v.pos_m[a], float(v.heading_rad[a])))
    if len(matched) < MIN_PAIRS:
        return base.with_(info={"calibrated": False, "reason": f"only {len(matched)} matched calibration pairs"})

    def yaws(f):
        cam = base.with_(focal_px=float(f))
        out = []
        for pr, pq, dh, _, _ in matched:
            g = two_view(pr, pq, cam, ver_cfg)
            out.append((g.raw_yaw_rad, dh, g.yaw_ok and g.inliers >= ver_cfg.min_inliers, g))
        return out

    f0 = float(np.clip(cam_cfg.focal_px, cam_cfg.focal_min_px, cam_cfg.focal_max_px))
    y0 = yaws(f0)
    ok0 = [(r, d) for r, d, ok, _ in y0 if ok]
    if len(ok0) < MIN_PAIRS:
        return base.with_(info={"calibrated": False, "reason": f"only {len(ok0)} verified calibration pairs"})
    yaw_sign = 1 if sum(r * d for r, d in ok0) >= 0 else -1

    seen: dict[float, tuple] = {}  # the fine grid shares 3 focal lengths with the coarse one, the answer 1

    def err(f):
        f = float(f)
        if f not in seen:
            ys = yaws(f)
            e = [abs(yaw_sign * r - d) for r, d, ok, _ in ys if ok]
            seen[f] = (float(np.median(e)) if len(e) >= MIN_PAIRS else np.inf), ys
        return seen[f]

    grid = np.linspace(cam_cfg.focal_min_px, cam_cfg.focal_max_px, 11)
    errs = [err(f)[0] for f in grid]
    best = float(grid[int(np.argmin(errs))])
    step = grid[1] - grid[0]
    fine = np.linspace(max(cam_cfg.focal_min_px, best - step), min(cam_cfg.focal_max_px, best + step), 9)
    fine_errs = [err(f)[0] for f in fine]
    focal = float(fine[int(np.argmin(fine_errs))])
    yaw_err, ys = err(focal)
    # lateral sign: floor direction of the displacement, relative to the earlier frame's heading
    lat = []
    for (pr, pq, dh, dp, h), (_, _, ok, g) in zip(matched, ys):
        if ok and g.bearing_ok and np.linalg.norm(dp) >= MIN_STEP_M:
            lat.append((g.raw_bearing_rad, float(wrap_rad(np.arctan2(dp[1], dp[0]) - h))))
    lat_errs = {s: float(np.median([abs(wrap_rad(s * r - d)) for r, d in lat])) if lat else np.inf for s in (-1, 1)}
    lateral_sign = -1 if lat_errs[-1] <= lat_errs[1] else 1
    info = {"calibrated": True, "pairs_matched": len(matched), "pairs_verified": len(ok0),
            "pairs_with_bearing": len(lat), "yaw_median_abs_err_deg": float(np.degrees(yaw_err)),
            "yaw_median_abs_err_deg_other_sign": float(np.degrees(np.median(
                [abs(-yaw_sign * r - d) for r, d, ok, _ in ys if ok]))),
            "bearing_median_abs_err_deg": float(np.degrees(lat_errs[lateral_sign])),
            "bearing_median_abs_err_deg_other_sign": float(np.degrees(lat_errs[-lateral_sign])),
            "focal_grid_px": [round(float(f), 2) for f in np.concatenate([grid, fine])],
            "focal_grid_err_deg": [round(float(np.degrees(e)), 4) for e in errs + fine_errs],
            "videos": [int(v.video_id) for v in videos]}
    if not lat:
        lateral_sign = cam_cfg.lateral_sign
        info["lateral_sign_from"] = "config (no pair with a bearing)"
    cam = replace(base, focal_px=focal, yaw_sign=yaw_sign, lateral_sign=lateral_sign, calibrated=True, info=info)
    log.info("camera calibrated on videos %s: focal %.1f px, yaw sign %d, lateral sign %d (yaw err %.2f deg)",
             info["videos"], focal, yaw_sign, lateral_sign, info["yaw_median_abs_err_deg"])
    if path is not None:
        atomic_write_text(path, json.dumps({"focal_px": focal, "yaw_sign": yaw_sign, "lateral_sign": lateral_sign,
                                            "info": info}, indent=1))
    return cam
