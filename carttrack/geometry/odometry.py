"""Visual odometry between consecutive frames of a video.

For every step ``i`` (frame ``i - 1`` to frame ``i``) the local features of the two
frames (:mod:`carttrack.geometry.local_features`, the cache verification uses) are
matched (RootSIFT, Lowe ratio test, :func:`~carttrack.geometry.verification.ratio_matches`)
and :func:`~carttrack.geometry.verification.two_view` (``cv2.findEssentialMat`` with
USAC + ``cv2.recoverPose``, the camera calibrated on the reference videos by
:func:`~carttrack.geometry.calibrate.calibrate_camera`) gives the relative yaw and the
bearing of the later camera seen from the earlier one. With the calibrated sign
conventions of :class:`~carttrack.geometry.camera.PinholeCamera`:

* ``dtheta_rad = yaw_sign * raw yaw`` (the heading change);
* ``dir_rad = lateral_sign * raw bearing``: the direction of the displacement in the
  earlier body frame, ``atan2(left, forward)`` (0 ahead, pi backwards).

Each step is one of (``StepKind``):

* ``FULL``: rotation and direction;
* ``ROTATION``: rotation only, no direction: a standing cart (median flow below
  ``static_flow_px``: rotation 0) or no parallax (the rotation alone explains the
  matches: median rotation-compensated displacement below ``min_parallax_px``);
* ``EMPTY``: nothing, for one of the reasons of ``REASONS``: a time gap
  (``dt > max_dt_s``), too few matches or inliers, a failed RANSAC, an implausible
  turn (``|dtheta| > max_turn_rate_deg_per_s * dt``). Step 0 is always empty.

Metric step (``[odometry] metric_step``, on by default): the floor fills the lower part of the
frames and the camera rides at a fixed height, so matches at least ``floor_min_tan_down``
(``(v - cy) / f``) below the optical axis in both frames are taken as floor points, related
by the plane-induced homography ``R + u n^T`` (``u = t / h``: the translation over the
camera's height ``h``, ``n`` the floor normal in the camera frame, from the camera's
pitch). With the rotation the essential matrix measured (its heading change, about the
floor normal) the only unknown is ``u``, two numbers in the floor plane, linear in the
derotated parallax of the floor points (:func:`~carttrack.geometry.floor.floor_displacement`: exhaustive one-point
hypotheses, the one with the most inliers within ``floor_threshold_px``, least squares
on its inliers). ``h`` (least squares of the labelled step lengths against ``|u|``) and
the pitch (a grid, the one with the smallest median length error) are calibrated on the
reference videos' labelled steps (:meth:`VisualOdometry.calibration`). Where fewer than
``floor_min_inliers`` floor points agree the step has no metric length (reason in
``SCALE_REASONS``) and the trackers fall back to the motion model's speed; a standing
step (static flow) is a metric zero displacement. The sigma of a metric step (per axis)
is the ``coverage`` quantile of the reference steps' per-axis error, binned by
``1 / sqrt(floor inliers)``; that of a standing step is the quantile of the labelled
displacement on the reference steps called standing.
(``cv2.findHomography`` + ``cv2.decomposeHomographyMat`` on the same floor matches, eight
free parameters instead of two, was measured and is worse: evaluation/results_odometry_scale.md.)

The standard deviations are calibrated on the labelled reference videos (never on the
query). On EgoCart the error of a full step does not depend on its inlier count but
grows with how sideways the measured direction is (``|sin dir_rad|``): a turn seen with
little parallax trades rotation for sideways translation (the rotation-translation
ambiguity of a narrow camera), overestimating the turn while the direction swings
sideways. So, on ``calibration_steps`` consecutive reference steps, the absolute errors
against the labelled heading change (and direction of the displacement, on steps moving
at least ``calibration_min_step_m``) are binned by ``|sin dir_rad|``; the sigma is the
per-bin ``coverage`` quantile (68.3 %: ``|error| <= sigma`` as often as for a normal),
non-decreasing, interpolated between the bins (:class:`SigmaModel`). Rotation-only steps
get one sigma of their own. The calibration is cached under
``CACHE/odometry`` (JSON, content-keyed by the features' parameters, the config, the
camera and the reference set; written atomically).

>>> vo = VisualOdometry.from_file(None, cache_dir)
>>> odo = vo.estimate(video, reference_videos)   # carttrack.odometry.Odometry
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from ..angles import wrap_rad
from ..cache import atomic_save_npz, atomic_write_text, code_digest, load_npz, stable_hash
from ..config import OdometryConfig, VerifySection, load_config
from ..odometry import Odometry
from .calibrate import calibrate_camera
from .camera import PinholeCamera
from .floor import floor_displacement, trimmed_height
from .local_features import LocalFeatureSet, LocalFeatureStore, SiftExtractor
from ..threads import one_blas_thread
from .verification import FEW_MATCHES, NO_PARALLAX, OK, RANSAC_FAILED, STATIC, YAW_TOO_LARGE, ratio_matches, root_sift, \
    two_view

log = logging.getLogger(__name__)

EMPTY, ROTATION, FULL = 0, 1, 2
KIND_NAMES = {EMPTY: "empty", ROTATION: "rotation-only", FULL: "full"}
# why a step is what it is
R_FULL, R_STATIC, R_NO_PARALLAX, R_FIRST, R_GAP, R_FEW_MATCHES, R_FEW_INLIERS, R_RANSAC, R_TURN = range(9)
REASONS = {R_FULL: "full", R_STATIC: "standing", R_NO_PARALLAX: "no parallax", R_FIRST: "first frame",
           R_GAP: "time gap", R_FEW_MATCHES: "too few matches", R_FEW_INLIERS: "too few inliers",
           R_RANSAC: "RANSAC failed", R_TURN: "implausible turn"}
# why a step has (or has no) metric displacement
S_FLOOR, S_STANDING, S_FEW_FLOOR, S_NO_STEP, S_OFF, S_UNCALIBRATED = range(6)
SCALE_REASONS = {S_FLOOR: "floor plane", S_STANDING: "standing (zero)", S_FEW_FLOOR: "too few floor inliers",
                 S_NO_STEP: "empty step", S_OFF: "metric step off", S_UNCALIBRATED: "scale not calibrated"}
CALIBRATION_VERSION = 3
ODOMETRY_THREADS = 2  # frame pairs matched side by side by VisualOdometry.raw_steps (same results as one)
MIN_PAIRS_PER_THREAD = 64  # fewer pairs per thread: one thread
MIN_CALIBRATION_SAMPLES = 20


@dataclass(frozen=True)
class SigmaModel:
    """A sigma (radians) as a function of a covariate: piecewise linear through the
    knots ``(x, sigma)``, constant beyond them, at least ``floor``."""

    x: tuple
    sigma: tuple
    floor: float
    samples: int = 0

    def __post_init__(self):
        object.__setattr__(self, "x", tuple(float(v) for v in self.x))
        object.__setattr__(self, "sigma", tuple(float(v) for v in self.sigma))
        if not self.x or len(self.x) != len(self.sigma) or any(np.diff(self.x) < 0):
            raise ValueError("SigmaModel needs as many sigmas as knots, knots non-decreasing")

    def __call__(self, covariate) -> np.ndarray:
        c = np.nan_to_num(np.asarray(covariate, float), nan=0.0)
        return np.maximum(self.floor, np.interp(c, self.x, self.sigma))


def fit_sigma(abs_err: np.ndarray, covariate: np.ndarray, bins: int, coverage: float, floor: float,
              default: float) -> SigmaModel:
    """Sigma per bin of ``covariate`` (equal counts, at least 30 a bin): the ``coverage``
    quantile of ``abs_err`` in the bin (robust: the tail does not move it), made
    non-decreasing in the covariate. A constant ``default`` with fewer than
    ``MIN_CALIBRATION_SAMPLES`` samples."""
    e = np.asarray(abs_err, float)
    c = np.asarray(covariate, float)
    ok = np.isfinite(e) & np.isfinite(c)
    e, c = e[ok], c[ok]
    if len(e) < MIN_CALIBRATION_SAMPLES:
        return SigmaModel((0.0,), (float(max(default, floor)),), float(floor), int(len(e)))
    nb = int(max(1, min(bins, len(e) // 30)))
    if np.ptp(c) <= 1e-12:
        nb = 1
    order = np.argsort(c, kind="stable")
    groups = [g for g in np.array_split(order, nb) if len(g)]
    x = np.array([np.median(c[g]) for g in groups])
    q = np.maximum.accumulate([max(float(np.quantile(e[g], coverage)), floor, 1e-9) for g in groups])
    x = np.maximum.accumulate(x)
    return SigmaModel(tuple(x), tuple(q), float(floor), int(len(e)))


@dataclass(frozen=True)
class ScaleCalibration:
    """The metric step's calibration: the camera's height above the floor (m) and pitch
    (rad, positive: looking down), the sigma (m, per axis) of a floor step vs
    ``1 / sqrt(floor inliers)`` and of a standing step (constant)."""

    height_m: float
    pitch_rad: float
    xy: SigmaModel
    standing: SigmaModel


@dataclass(frozen=True)
class OdometryCalibration:
    """``theta``: heading-change sigma of a full step vs ``|sin dir|``; ``theta_rotation``:
    of a rotation-only step (constant); ``dir``: direction sigma vs ``|sin dir|``;
    ``scale``: the metric step's (None: no metric step)."""

    theta: SigmaModel
    theta_rotation: SigmaModel
    dir: SigmaModel
    info: dict
    scale: ScaleCalibration | None = None

    def to_json(self) -> str:
        d = {"theta": asdict(self.theta), "theta_rotation": asdict(self.theta_rotation), "dir": asdict(self.dir),
             "info": self.info}
        if self.scale is not None:
            d["scale"] = asdict(self.scale)
        return json.dumps(d, indent=1)

    @classmethod
    def from_json(cls, text: str) -> "OdometryCalibration":
        d = json.loads(text)
        sc = d.get("scale")
        scale = None if sc is None else ScaleCalibration(float(sc["height_m"]), float(sc["pitch_rad"]),
                                                         SigmaModel(**sc["xy"]), SigmaModel(**sc["standing"]))
        return cls(SigmaModel(**d["theta"]), SigmaModel(**d["theta_rotation"]), SigmaModel(**d["dir"]), d["info"],
                   scale)


def sideways(dir_rad) -> np.ndarray:
    """The covariate of the sigmas: ``|sin dir|`` (0 straight ahead or back, 1 sideways)."""
    return np.abs(np.sin(np.asarray(dir_rad, float)))


@dataclass(frozen=True)
class OdometrySteps:
    """Per-step results of one video (arrays of length N; step 0 empty)."""

    kind: np.ndarray          # EMPTY / ROTATION / FULL
    reason: np.ndarray        # R_* codes
    matches: np.ndarray
    inliers: np.ndarray
    dt_s: np.ndarray
    dtheta_rad: np.ndarray    # NaN where empty
    dir_rad: np.ndarray       # NaN unless full
    sigma_theta_rad: np.ndarray
    sigma_dir_rad: np.ndarray
    dpos_m: np.ndarray        # (N, 2) metric displacement (forward, left); NaN without a metric step
    sigma_xy_m: np.ndarray    # its sigma per axis; NaN without
    floor_inliers: np.ndarray  # inliers of the floor-plane fit (0 where not fitted)
    scale_reason: np.ndarray  # S_* codes: why the step has (no) metric displacement

    def __len__(self) -> int:
        return len(self.kind)

    def odometry(self, source: str = "visual") -> Odometry:
        """As the trackers take it; the metric sigmas were fitted on labelled reference
        steps (:meth:`VisualOdometry.calibration`), so they hold the labels' jitter."""
        return Odometry(self.dtheta_rad, self.sigma_theta_rad, self.dpos_m, self.sigma_xy_m,
                        self.dir_rad, self.sigma_dir_rad, source, xy_sigma_holds_jitter=True)

    def summary(self) -> str:
        k = Counter(self.kind.tolist())
        r = Counter(self.reason[self.kind == EMPTY].tolist())
        why = ", ".join(f"{REASONS[c]} {m}" for c, m in sorted(r.items()))
        sc = Counter(self.scale_reason.tolist())
        metric = ", ".join(f"{SCALE_REASONS[c]} {m}" for c, m in sorted(sc.items()))
        return (f"{len(self)} steps: {k.get(FULL, 0)} full, {k.get(ROTATION, 0)} rotation-only "
                f"({int(np.sum(self.reason == R_STATIC))} standing), {k.get(EMPTY, 0)} empty ({why}); "
                f"metric: {metric}")


STEPS_VERSION = 2  # of the steps' cache entries (cache_dir/odometry/steps)


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """Digest of the code the steps come from (this module, the two-view geometry, the
    floor plane, the camera and the local features): changed code never reads older
    steps back."""
    from . import camera, floor, local_features, verification
    return code_digest(__file__, camera.__file__, floor.__file__, local_features.__file__, verification.__file__)


def _read_steps(path: Path | None) -> OdometrySteps | None:
    """Steps written by :meth:`VisualOdometry.steps`, or None (absent or unreadable)."""
    if path is None or not path.is_file():
        return None
    try:
        z = load_npz(path)
        return OdometrySteps(**{f.name: z[f.name] for f in fields(OdometrySteps)})
    except (OSError, ValueError, KeyError) as e:
        log.warning("unreadable odometry steps %s (%s): recomputing", path, e)
        return None


class VisualOdometry:
    """Visual odometry of videos; the camera and the sigmas calibrated once per
    reference set (memoised, and cached on disk when ``cache_dir`` is given)."""

    def __init__(self, cfg: OdometryConfig | None = None, cache_dir: Path | None = None, progress: bool = False,
                 seed: int = 0, store: LocalFeatureStore | None = None):
        self.cfg = cfg if cfg is not None else OdometryConfig()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.progress = progress
        self.store = store or LocalFeatureStore(SiftExtractor(self.cfg.local_features), self.cache_dir, progress)
        self.seed = int(seed)
        self._cameras: dict[str, PinholeCamera] = {}
        self._calibrations: dict[str, OdometryCalibration] = {}
        self._steps: dict[tuple, OdometrySteps] = {}  # per (video frames and features, reference set)
        self.timing = defaultdict(float)  # "pairs", "match_s", "geometry_s"

    @classmethod
    def from_file(cls, config_path: Path | None, cache_dir: Path | None = None, progress: bool = False,
                  seed: int = 0) -> "VisualOdometry":
        return cls(load_config("odometry", config_path), cache_dir, progress, seed)

    # -- settings -------------------------------------------------------------------
    @property
    def pair_section(self) -> VerifySection:
        """The two-view settings as the verification's section (the camera calibration
        then shares its cache with the verification's when the values agree)."""
        o = self.cfg.odometry
        return VerifySection(ratio=o.ratio, min_matches=o.min_matches, ransac=o.ransac,
                             ransac_threshold_px=o.ransac_threshold_px, ransac_confidence=o.ransac_confidence,
                             ransac_max_iters=o.ransac_max_iters, min_inliers=o.min_inliers,
                             min_inlier_ratio=o.min_inlier_ratio, static_flow_px=o.static_flow_px,
                             min_parallax_px=o.min_parallax_px)

    @staticmethod
    def _set_key(reference) -> str:
        return stable_hash([[int(v.video_id), len(v), stable_hash(list(v.names))] for v in reference])

    def camera(self, reference) -> PinholeCamera:
        """The camera calibrated on ``reference`` (labelled videos), memoised per set."""
        key = self._set_key(reference)
        if key not in self._cameras:
            self._cameras[key] = calibrate_camera(list(reference), self.store, self.cfg.camera, self.pair_section,
                                                  self.cache_dir, self.seed)
        return self._cameras[key]

    # -- the steps ------------------------------------------------------------------
    def raw_steps(self, fs: LocalFeatureSet, t_s: np.ndarray, pairs: np.ndarray, camera: PinholeCamera,
                  floor_pitches_rad=()):
        """Two-view geometry of the frame pairs ``pairs`` (m, 2) (earlier, later) of one
        video: matches, inliers, status, raw yaw and bearing, the time step, and for each
        pitch of ``floor_pitches_rad`` (P of them) the floor displacement over the camera
        height (m, P, 2: forward, left; NaN where not fitted) and its inliers (m, P): of
        the moving and no-parallax pairs, see :func:`floor_displacement`."""
        sec = self.pair_section
        o = self.cfg.odometry
        pairs = np.asarray(pairs, int).reshape(-1, 2)
        m = len(pairs)
        matches = np.zeros(m, np.int32)
        inliers = np.zeros(m, np.int32)
        status = np.full(m, FEW_MATCHES, np.int8)
        yaw = np.zeros(m)
        bear = np.zeros(m)
        pitches = [float(x) for x in floor_pitches_rad]
        floor = np.full((m, len(pitches), 2), np.nan)
        floor_inl = np.zeros((m, len(pitches)), np.int32)
        Ki = camera.inverse_matrix
        thr = o.floor_threshold_px / camera.focal_px

        def chunk(lo: int, hi: int) -> dict:
            """Pairs ``lo:hi`` into the arrays (disjoint rows per chunk); its timing."""
            timing = defaultdict(float)
            rs: dict[int, np.ndarray] = {}  # RootSIFT of the frames of the current pair
            for j in range(lo, hi):
                a, b = int(pairs[j, 0]), int(pairs[j, 1])
                ka, da = fs.get(a)
                kb, db = fs.get(b)
                if len(ka) < sec.min_matches or len(kb) < sec.min_matches:
                    continue
                t0 = time.perf_counter()
                rs = {f: rs[f] if f in rs else root_sift(d) for f, d in ((a, da), (b, db))}
                iq, ir = ratio_matches(rs[b] @ rs[a].T, sec.ratio)
                t1 = time.perf_counter()
                g = two_view(ka[ir], kb[iq], camera, sec)
                timing["match_s"] += t1 - t0
                timing["geometry_s"] += time.perf_counter() - t1
                timing["pairs"] += 1
                matches[j], inliers[j], status[j] = g.matches, g.inliers, g.status
                yaw[j], bear[j] = g.raw_yaw_rad, g.raw_bearing_rad
                if pitches and g.status in (OK, NO_PARALLAX):
                    t2 = time.perf_counter()
                    rr = np.column_stack([ka[ir], np.ones(len(ir))]) @ Ki.T
                    rq = np.column_stack([kb[iq], np.ones(len(iq))]) @ Ki.T
                    for k, pitch in enumerate(pitches):
                        f, r, ni = floor_displacement(rr, rq, g.raw_yaw_rad, pitch, thr, o.floor_min_tan_down)
                        floor[j, k] = f, camera.lateral_sign * r
                        floor_inl[j, k] = ni
                    timing["floor_s"] += time.perf_counter() - t2
            return timing

        # pairs are independent (USAC is seeded per call), so contiguous chunks run side by side
        # (OpenCV and BLAS release the GIL): the same arrays as one thread (test). One BLAS thread
        # (a process-wide setting, set here once): a 300 x 300 product gains nothing from threads and
        # loses up to 30x on busy cores
        n_threads = max(1, min(ODOMETRY_THREADS, os.cpu_count() or 1, m // MIN_PAIRS_PER_THREAD))
        bounds = np.linspace(0, m, n_threads + 1).astype(int)
        with one_blas_thread():
            if n_threads == 1:
                timings = [chunk(0, m)]
            else:
                from concurrent.futures import ThreadPoolExecutor
                with ThreadPoolExecutor(n_threads) as pool:
                    timings = list(pool.map(chunk, bounds[:-1], bounds[1:]))
        for tm in timings:
            for key, value in tm.items():
                self.timing[key] += value
        t = np.asarray(t_s, float)
        dt = t[pairs[:, 1]] - t[pairs[:, 0]] if m else np.zeros(0)
        return matches, inliers, status, yaw, bear, dt, floor, floor_inl

    def classify(self, matches, inliers, status, dtheta, dt):
        """Kind and reason of each step (arrays)."""
        o = self.cfg.odometry
        m = len(status)
        kind = np.full(m, EMPTY, np.int8)
        reason = np.full(m, R_FEW_MATCHES, np.int8)
        few_inl = (inliers < o.min_inliers) | (inliers < o.min_inlier_ratio * np.maximum(matches, 1))
        turn = np.abs(dtheta) > np.radians(o.max_turn_rate_deg_per_s) * np.maximum(dt, 0.0)
        gap = ~(dt > 0) | (dt > o.max_dt_s)
        moving = status == OK
        rot = (status == STATIC) | (status == NO_PARALLAX)
        for j in range(m):
            if gap[j]:
                reason[j] = R_GAP
            elif status[j] == FEW_MATCHES:
                reason[j] = R_FEW_MATCHES
            elif status[j] == RANSAC_FAILED:
                reason[j] = R_RANSAC
            elif status[j] == YAW_TOO_LARGE or ((moving[j] or rot[j]) and turn[j]):
                reason[j] = R_TURN
            elif few_inl[j]:
                reason[j] = R_FEW_INLIERS
            elif moving[j]:
                kind[j], reason[j] = FULL, R_FULL
            elif rot[j]:
                kind[j], reason[j] = ROTATION, (R_STATIC if status[j] == STATIC else R_NO_PARALLAX)
        return kind, reason

    def _evaluate(self, fs: LocalFeatureSet, t_s, pairs, camera: PinholeCamera, floor_pitches_rad=()):
        matches, inliers, status, yaw, bear, dt, floor, floor_inl = self.raw_steps(fs, t_s, pairs, camera,
                                                                                  floor_pitches_rad)
        dtheta = wrap_rad(camera.heading_change_rad(yaw))
        direction = wrap_rad(camera.lateral_sign * bear)
        kind, reason = self.classify(matches, inliers, status, dtheta, dt)
        return matches, inliers, dt, kind, reason, dtheta, direction, floor, floor_inl

    def pitch_grid_rad(self) -> np.ndarray:
        """The pitches the scale calibration tries (``pitch_min_deg`` .. ``pitch_max_deg``)."""
        o = self.cfg.odometry
        k = int(math.floor((o.pitch_max_deg - o.pitch_min_deg) / o.pitch_step_deg + 1e-9))
        return np.radians(o.pitch_min_deg + o.pitch_step_deg * np.arange(k + 1))

    def metric_steps(self, kind, reason, floor, floor_inl, scale: "ScaleCalibration | None"):
        """Per step the metric displacement (m, 2), its sigma and the scale reason, from the
        floor fits ``floor`` (m, 2) / ``floor_inl`` (m,) at the calibrated pitch."""
        o = self.cfg.odometry
        m = len(kind)
        dpos = np.full((m, 2), np.nan)
        sig = np.full(m, np.nan)
        why = np.full(m, S_OFF if not o.metric_step else S_UNCALIBRATED, np.int8)
        if not o.metric_step or scale is None:
            return dpos, sig, why
        standing = (kind == ROTATION) & (reason == R_STATIC)
        ok = (kind != EMPTY) & ~standing & (floor_inl >= o.floor_min_inliers) & np.isfinite(floor[:, 0])
        why[:] = S_FEW_FLOOR
        why[kind == EMPTY] = S_NO_STEP
        why[standing] = S_STANDING
        why[ok] = S_FLOOR
        dpos[ok] = scale.height_m * floor[ok]
        sig[ok] = scale.xy(1.0 / np.sqrt(np.maximum(floor_inl[ok], 1)))
        dpos[standing] = 0.0
        sig[standing] = scale.standing(0.0)
        return dpos, sig, why

    # -- calibration ----------------------------------------------------------------
    def calibration(self, reference, camera: PinholeCamera | None = None) -> OdometryCalibration:
        """The sigma models fitted on consecutive steps of ``reference`` (labelled)."""
        camera = camera if camera is not None else self.camera(reference)
        o = self.cfg.odometry
        reference = [v for v in reference if v.labelled and len(v) >= 2]
        sets = [self.store.video_features(v) for v in reference]
        key = stable_hash({"v": CALIBRATION_VERSION, "code": _code_digest(), "odometry": asdict(o),
                           "features": self.store.extractor.params,
                           "camera": [round(camera.focal_px, 6), list(camera.principal_px), camera.yaw_sign,
                                      camera.lateral_sign, list(camera.size_wh)],
                           "videos": [[int(v.video_id), stable_hash(list(v.names)),
                                       stable_hash(np.round(v.pos_m, 4).tolist()),
                                       stable_hash(np.round(v.heading_rad, 5).tolist())] for v in reference],
                           "sets": [stable_hash([int(s.offsets[-1]), s.keypoints_px[:50].tolist()]) for s in sets]})
        if key in self._calibrations:
            return self._calibrations[key]
        path = self.cache_dir / "odometry" / f"{key}.json" if self.cache_dir is not None else None
        if path is not None and path.is_file():
            try:
                cal = OdometryCalibration.from_json(path.read_text())
                self._calibrations[key] = cal
                log.info("odometry calibration from cache %s", path)
                return cal
            except (OSError, ValueError, KeyError, TypeError):
                log.warning("unreadable odometry calibration %s: recomputing", path)
        cand = []
        for vi, v in enumerate(reference):
            a = np.arange(len(v) - 1)
            dt = v.t_s[a + 1] - v.t_s[a]
            ok = (dt > 0) & (dt <= o.max_dt_s)
            cand += [(vi, int(x)) for x in a[ok]]
        if len(cand) > o.calibration_steps:
            cand = [cand[i] for i in np.unique(np.linspace(0, len(cand) - 1, o.calibration_steps).astype(int))]
        th_err, th_cov, rot_err, dir_err, dir_cov = [], [], [], [], []
        sc_kind, sc_reason, sc_floor, sc_inl, sc_lab = [], [], [], [], []
        pitches = self.pitch_grid_rad() if o.metric_step else np.zeros(0)
        by_video: dict[int, list[int]] = defaultdict(list)
        for vi, a in cand:
            by_video[vi].append(a)
        for vi, starts in by_video.items():
            v = reference[vi]
            pairs = np.column_stack([starts, np.asarray(starts) + 1])
            _, _, _, kind, reason, dth, dirr, floor, floor_inl = self._evaluate(sets[vi], v.t_s, pairs, camera,
                                                                                pitches)
            lab_dth = wrap_rad(v.heading_rad[pairs[:, 1]] - v.heading_rad[pairs[:, 0]])
            dp = v.pos_m[pairs[:, 1]] - v.pos_m[pairs[:, 0]]
            h0 = v.heading_rad[pairs[:, 0]]
            fwd = np.cos(h0) * dp[:, 0] + np.sin(h0) * dp[:, 1]
            left = -np.sin(h0) * dp[:, 0] + np.cos(h0) * dp[:, 1]
            lab_dir = np.arctan2(left, fwd)
            f = kind == FULL
            r = kind == ROTATION
            th_err += np.abs(wrap_rad(dth[f] - lab_dth[f])).tolist()
            th_cov += sideways(dirr[f]).tolist()
            rot_err += np.abs(wrap_rad(dth[r] - lab_dth[r])).tolist()
            mv = f & (np.hypot(fwd, left) >= o.calibration_min_step_m)
            dir_err += np.abs(wrap_rad(dirr[mv] - lab_dir[mv])).tolist()
            dir_cov += sideways(dirr[mv]).tolist()
            sc_kind.append(kind)
            sc_reason.append(reason)
            sc_floor.append(floor)
            sc_inl.append(floor_inl)
            sc_lab.append(np.column_stack([fwd, left]))
        fl_th, df_th = np.radians(o.min_sigma_theta_deg), np.radians(o.default_sigma_theta_deg)
        theta = fit_sigma(np.array(th_err), np.array(th_cov), o.calibration_bins, o.coverage, fl_th, df_th)
        theta_rot = fit_sigma(np.array(rot_err), np.zeros(len(rot_err)), 1, o.coverage, fl_th, df_th)
        dirm = fit_sigma(np.array(dir_err), np.array(dir_cov), o.calibration_bins, o.coverage,
                         np.radians(o.min_sigma_dir_deg), np.radians(o.default_sigma_dir_deg))
        th_err = th_err + rot_err
        info = {"videos": [int(v.video_id) for v in reference], "steps": len(cand), "theta_samples": len(th_err),
                "rotation_samples": len(rot_err), "dir_samples": len(dir_err),
                "theta_median_abs_err_deg": float(np.degrees(np.median(th_err))) if th_err else None,
                "dir_median_abs_err_deg": float(np.degrees(np.median(dir_err))) if dir_err else None,
                "camera_focal_px": float(camera.focal_px), "yaw_sign": int(camera.yaw_sign),
                "lateral_sign": int(camera.lateral_sign)}
        scale = None
        if o.metric_step and sc_kind:
            scale, info["scale"] = self._calibrate_scale(
                np.concatenate(sc_kind), np.concatenate(sc_reason), np.concatenate(sc_floor),
                np.concatenate(sc_inl), np.concatenate(sc_lab), pitches)
        cal = OdometryCalibration(theta, theta_rot, dirm, info, scale)
        log.info("odometry sigmas calibrated on videos %s (%d steps): theta %.3g-%.3g deg (full), %.3g deg "
                 "(rotation-only), dir %.3g-%.3g deg", info["videos"], len(cand), np.degrees(theta.sigma[0]),
                 np.degrees(theta.sigma[-1]), np.degrees(theta_rot.sigma[0]), np.degrees(dirm.sigma[0]),
                 np.degrees(dirm.sigma[-1]))
        if path is not None:
            atomic_write_text(path, cal.to_json())
        self._calibrations[key] = cal
        return cal

    def _calibrate_scale(self, kind, reason, floor, floor_inl, lab, pitches):
        """The camera height and pitch, and the metric sigmas, from reference steps: per
        pitch of the grid the height is the (trimmed) least squares of the labelled step
        lengths against the floor fits' lengths, on the steps with a floor fit; the pitch
        kept is the one with the smallest median length error. Returns the
        :class:`ScaleCalibration` (None with fewer than ``MIN_CALIBRATION_SAMPLES`` floor
        steps) and what it saw (for the calibration's info)."""
        o = self.cfg.odometry
        lab_len = np.hypot(lab[:, 0], lab[:, 1])
        moving = (kind != EMPTY) & ~((kind == ROTATION) & (reason == R_STATIC))
        fitted = moving[:, None] & (floor_inl >= o.floor_min_inliers) & np.isfinite(floor[..., 0])
        common = fitted.all(axis=1)  # the pitches are compared on the same steps (a lower pitch sees less floor)
        grid = []
        for k, pitch in enumerate(pitches):
            ok = fitted[:, k]
            raw_len = np.hypot(floor[:, k, 0], floor[:, k, 1])
            h = trimmed_height(raw_len[ok], lab_len[ok]) if ok.sum() >= MIN_CALIBRATION_SAMPLES else math.nan
            err = (float(np.median(np.abs(h * raw_len[common] - lab_len[common])))
                   if np.isfinite(h) and common.sum() >= MIN_CALIBRATION_SAMPLES else math.inf)
            grid.append((err, k, h, int(ok.sum())))
        info = {"pitch_grid_deg": [round(float(np.degrees(p)), 3) for p in pitches],
                "height_m_per_pitch": [None if not np.isfinite(g[2]) else round(g[2], 4) for g in grid],
                "median_len_err_m_per_pitch": [None if not np.isfinite(g[0]) else round(g[0], 4) for g in grid],
                "floor_steps_per_pitch": [g[3] for g in grid], "common_steps": int(common.sum())}
        finite = [g for g in grid if np.isfinite(g[0]) and g[2] > 0]
        if not finite:
            info["reason"] = "too few reference steps with a floor fit"
            log.warning("odometry scale not calibrated: too few reference steps with a floor fit")
            return None, info
        err, k, h, count = min(finite)
        ok = moving & (floor_inl[:, k] >= o.floor_min_inliers) & np.isfinite(floor[:, k, 0])
        e = np.abs(h * floor[ok, k] - lab[ok])  # (n, 2) per axis
        cov = np.repeat(1.0 / np.sqrt(np.maximum(floor_inl[ok, k], 1)), 2)
        xy = fit_sigma(e.reshape(-1), cov, o.calibration_bins, o.coverage, o.min_sigma_xy_m, o.default_sigma_xy_m)
        st = (kind == ROTATION) & (reason == R_STATIC)
        standing = fit_sigma(np.abs(lab[st]).reshape(-1), np.zeros(2 * int(st.sum())), 1, o.coverage,
                             o.min_sigma_xy_m, o.default_sigma_xy_m)
        scale = ScaleCalibration(float(h), float(pitches[k]), xy, standing)
        info.update({"height_m": float(h), "pitch_deg": float(np.degrees(pitches[k])), "floor_steps": int(ok.sum()),
                     "moving_steps": int(moving.sum()), "standing_steps": int(st.sum()),
                     "median_len_err_m": err, "sigma_xy_m": [float(x) for x in xy.sigma],
                     "sigma_standing_m": float(standing.sigma[0])})
        log.info("odometry scale calibrated: camera height %.3f m, pitch %.1f deg (median step-length error %.3f m "
                 "on %d floor steps), sigma %.3g-%.3g m, standing %.3g m", h, np.degrees(pitches[k]), err,
                 int(ok.sum()), xy.sigma[0], xy.sigma[-1], standing.sigma[0])
        return scale, info

    # -- the query ------------------------------------------------------------------
    def steps(self, video, reference) -> OdometrySteps:
        """Every step of ``video`` (labels, if any, unused), with kinds and reasons;
        memoised per (video, reference set), so every tracker of a fold shares one."""
        camera = self.camera(reference)
        cal = self.calibration(reference, camera)
        n = len(video)
        fs = self.store.video_features(video)
        if len(fs) != n or list(fs.names) != list(video.names):
            raise ValueError(f"video {getattr(video, 'video_id', '?')}: local features do not match its frames")
        memo = (stable_hash(list(video.names)), stable_hash(np.asarray(video.t_s, float).tolist()), id(fs),
                int(fs.offsets[-1]), self._set_key(reference), id(cal), camera)
        if memo in self._steps:
            return self._steps[memo]
        path = self._steps_path(video, camera, cal)
        out = _read_steps(path)
        if out is None:
            out = self._compute_steps(video, fs, camera, cal)
            if path is not None:
                atomic_save_npz(path, **asdict(out))
        log.info("visual odometry of video %s: %s", getattr(video, "video_id", "?"), out.summary())
        self._steps[memo] = out
        return out

    def _steps_path(self, video, camera: PinholeCamera, cal: "OdometryCalibration") -> Path | None:
        """Where the steps of ``video`` are kept (``cache_dir/odometry/steps``), keyed by
        its images (content) and times, the config, the camera, the calibrated sigmas,
        the seed, OpenCV's version and this package's two-view code; None without a cache."""
        if self.cache_dir is None:
            return None
        import cv2
        key = stable_hash({"v": STEPS_VERSION, "cfg": asdict(self.cfg), "features": self.store.extractor.params,
                           "images": self.store.key(video.image_paths, video.names),
                           "t_s": stable_hash(np.asarray(video.t_s, float).tolist()),
                           "camera": [camera.focal_px, list(camera.principal_px), camera.yaw_sign,
                                      camera.lateral_sign, list(camera.size_wh)],
                           "calibration": cal.to_json(), "seed": self.seed, "cv2": cv2.__version__,
                           "code": _code_digest()})
        return self.cache_dir / "odometry" / "steps" / f"{key}.npz"

    def _compute_steps(self, video, fs: LocalFeatureSet, camera: PinholeCamera,
                       cal: "OdometryCalibration") -> OdometrySteps:
        n = len(video)
        pairs = np.column_stack([np.arange(n - 1), np.arange(1, n)]) if n >= 2 else np.zeros((0, 2), int)
        pitch = [cal.scale.pitch_rad] if self.cfg.odometry.metric_step and cal.scale is not None else []
        matches, inliers, dt, kind, reason, dth, dirr, floor, floor_inl = self._evaluate(
            fs, np.asarray(video.t_s, float), pairs, camera, pitch)
        floor = floor[:, 0] if pitch else np.full((len(kind), 2), np.nan)
        floor_inl = floor_inl[:, 0] if pitch else np.zeros(len(kind), np.int32)
        dpos, sig_xy, sreason = self.metric_steps(kind, reason, floor, floor_inl, cal.scale)

        def pad(a, fill, dtype=None):
            return np.concatenate([np.full(1, fill, dtype or np.asarray(a).dtype), a]) if n else np.zeros(0, dtype)
        kind, reason = pad(kind, EMPTY, np.int8), pad(reason, R_FIRST, np.int8)
        matches, inliers, dt = pad(matches, 0, np.int32), pad(inliers, 0, np.int32), pad(dt, np.nan, float)
        dth, dirr = pad(dth, np.nan, float), pad(dirr, np.nan, float)
        dpos = np.concatenate([np.full((1, 2), np.nan), dpos]) if n else np.zeros((0, 2))
        sig_xy, floor_inl = pad(sig_xy, np.nan, float), pad(floor_inl, 0, np.int32)
        sreason = pad(sreason, S_NO_STEP, np.int8)
        has = kind != EMPTY
        full = kind == FULL
        out = OdometrySteps(kind, reason, matches, inliers, dt,
                            np.where(has, dth, np.nan), np.where(full, dirr, np.nan),
                            np.where(full, cal.theta(sideways(dirr)), np.where(has, cal.theta_rotation(0.0), np.nan)),
                            np.where(full, cal.dir(sideways(dirr)), np.nan), dpos, sig_xy, floor_inl, sreason)
        return out

    def estimate(self, video, reference) -> Odometry:
        """The :class:`~carttrack.odometry.Odometry` of ``video`` (``len(video)`` steps),
        the camera and the sigmas calibrated on ``reference`` (labelled videos)."""
        return self.steps(video, reference).odometry()
