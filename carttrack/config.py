"""Typed tracker configuration, loaded from TOML.

The canonical defaults live in the dataclasses below; ``configs/NAME.toml`` (pf,
smoother, ukf) mirror them key for key, with a comment on every key. A config file
may leave keys out (they keep their defaults) but may not name a key or a section
that does not exist, nor give a value of the wrong type: both raise
:class:`~carttrack.errors.ConfigError` naming the file and the key.

Which file a tracker reads: ``StoreContext.config_path`` when set, else the
defaults (identical to ``configs/NAME.toml``). ``fixedlag`` reads the smoother's
file (its ``[fixedlag]`` section).

Sections: ``[motion]`` (the cart's motion model), ``[measurement]`` (the measurement
likelihood and its calibration), ``[map]`` (the store map prior), and one section per
tracker: ``[pf]``, ``[smoother]``, ``[fixedlag]``, ``[ukf]``.

The geometric verification of retrieval candidates has a config of its own,
``configs/verify.toml`` (``load_config("verify", path)``, :class:`VerifyConfig`):
``[verify]`` (matching, RANSAC, thresholds, pose refinement), ``[camera]`` (the pinhole
camera and its calibration) and ``[local_features]`` (SIFT; these keys key the cache).

The visual odometry between consecutive frames has ``configs/odometry.toml``
(``load_config("odometry", path)``, :class:`OdometryConfig`): ``[odometry]`` (matching,
RANSAC, the validity of a step, the calibration of its sigmas) and the ``[camera]`` and
``[local_features]`` sections of the verification (equal values share their caches).
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from .cache import stable_hash
from .errors import ConfigError


# The rule of a key is declared with its field (checked by _build for every key a file
# gives); rules across keys are in _validate / _validate_verify.

def between(default, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False):
    """A key whose value must lie between ``lo`` and ``hi`` (open ends as asked)."""
    return field(default=default, metadata={"rule": (float(lo), float(hi), lo_open, hi_open)})


def positive(default):
    return field(default=default, metadata={"rule": (0.0, math.inf, True, False)})


def non_negative(default):
    return field(default=default, metadata={"rule": (0.0, math.inf, False, False)})


def at_least(minimum: int, default):
    return field(default=default, metadata={"rule": (float(minimum), math.inf, False, False)})


def rule_text(rule) -> str:
    """The rule of a key in words, for its error message."""
    lo, hi, lo_open, hi_open = rule
    if math.isinf(hi):
        if lo == 0.0:
            return "must be positive" if lo_open else "must be non-negative"
        return f"must be {'more than' if lo_open else 'at least'} {lo:g}"
    return f"must lie in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def _check_rule(path, key: str, f: dataclasses.Field, value) -> None:
    rule = f.metadata.get("rule")
    if rule is None:
        return
    lo, hi, lo_open, hi_open = rule
    if (value <= lo if lo_open else value < lo) or (value >= hi if hi_open else value > hi):
        raise ConfigError(f"{path}: key {key!r} {rule_text(rule)}")


@dataclass(frozen=True)
class MotionConfig:
    """A pushed cart: (x, y, heading) plus a signed speed along the heading."""

    speed_max_mps: float = positive(1.5)  # forward speed limit of the speed state
    reverse_max_mps: float = non_negative(0.3)  # backward speed limit (carts are pulled back sometimes)
    speed_sigma_mps_per_sqrt_s: float = positive(0.25)  # speed random walk: std of the change over 1 s
    heading_sigma_rad_per_sqrt_s: float = positive(0.3)  # heading random walk: std of the change over 1 s
    spin_rate_per_s: float = non_negative(0.05)  # rate of turns on the spot (heavy-tailed heading noise)
    spin_sigma_rad: float = non_negative(0.8)  # std of such a turn
    jitter_sigma_m: float = positive(0.08)  # per-frame position noise (label jitter)
    lateral_sigma_mps: float = positive(0.15)  # drift across the heading, std per second
    coherence_s: float = positive(2.0)  # the speed is extrapolated over at most this long a dt
    gap_sigma_mps: float = positive(0.4)  # isotropic position std per second of a gap beyond coherence_s
    gap_heading_sigma_rad_per_s: float = non_negative(0.1)  # heading std per second of a gap beyond coherence_s
    max_gap_s: float = positive(600.0)  # a gap counts as at most this long: beyond it the cart may be anywhere (the noise stops growing)
    smoother_speed_sigma_mps: float = positive(0.45)  # smoother (no speed state): std of the forward step per second
    odometry_outlier_prob: float = between(0.1, 0.0, 1.0)  # odometry: share of particles propagated blind each step (robust to a wrong step)
    odometry_gate_sigmas: float = non_negative(0.0)  # odometry: a step further than this many sigmas from the estimate is left out (0: no gate)
    odometry_max_jerk_deg: float = non_negative(8.0)  # odometry (smoothers, UKF): a step turning this much more or less than its neighbours (median) is a failure (0: off)
    odometry_gate_slack_deg: float = non_negative(3.0)  # odometry: angle added (in quadrature) to its sigmas in that gate
    odometry_gate_slack_m: float = non_negative(0.3)  # odometry: distance added (in quadrature) to a metric step's sigma in that gate
    odometry_robust_k: float = positive(2.0)  # odometry: Cauchy kernel width of the smoothers' odometry factors, in sigmas


@dataclass(frozen=True)
class MeasurementConfig:
    """Mixture likelihood over the top-K candidates plus an outlier floor."""

    calibrate: bool = True               # fit the scales below from StoreContext.calibration when present
    top_k: int = at_least(1, 10)  # candidates used per frame (at most the localizer's K)
    sigma_pos_m: float = positive(0.6)  # inlier position std (used when not calibrated)
    sigma_heading_deg: float = positive(12.0)  # inlier heading std (used when not calibrated)
    temperature: float = positive(0.02)  # softmax temperature over scores (used when not calibrated)
    rank_decay: float = non_negative(0.1)  # log-weight lost per rank (used when not calibrated)
    inlier_logit: float = 1.5            # logit of P(some candidate is an inlier) (used when not calibrated)
    inlier_logit_slope: float = 0.0      # d logit / d top score, centred at 0.9 (used when not calibrated)
    inlier_margin_slope: float = 0.0     # d logit / d (top - last candidate's score), centred at 0.05 (used when not calibrated)
    inlier_window_slope: float = 0.0     # d logit / d trailing mean of the top score (used when not calibrated)
    inlier_window_margin_slope: float = 0.0    # d logit / d trailing mean of the margin (used when not calibrated)
    inlier_evidence_slope: float = 0.0   # d logit / d log(1 + most essential-matrix inliers), verified input (used when not calibrated)
    inlier_gain: float = 0.0             # candidate weight logit per log(1 + its inliers), verified input (used when not calibrated)
    refined_logit: float = 0.0           # candidate weight logit of a pose refined from bearings (used when not calibrated)
    score_window: int = at_least(1, 7)  # frames of the trailing means (causal)
    heading_outlier_prob: float = between(0.1, 0, 1, hi_open=True)  # P(a right-place candidate faces another way) (used when not calibrated)
    cov_scale: float = positive(1.0)  # multiplies a localizer's own covariance (used when not calibrated)
    min_sigma_pos_m: float = positive(0.15)  # lower bound of the fitted position std; also added (in quadrature) to a localizer's own covariance
    min_sigma_heading_deg: float = positive(2.0)  # the same for the heading std
    min_inlier_prob: float = between(0.1, 0, 1, hi_open=True)  # lower bound of P(some candidate is an inlier) when tracking (the fitted
                                         # logistic extrapolates badly to conditions the calibration videos lack)
    likelihood_power: float = positive(0.7)  # tempering of every frame's likelihood (errors are correlated in time)
    novelty_min: float = between(1.0, 0, 1, lo_open=True)  # a frame retrieving only references of the last novelty_window frames
                                         # counts this much (1 = off); a new view counts fully
    novelty_window: int = at_least(1, 3)  # frames looked back for repeated references


@dataclass(frozen=True)
class MapConfig:
    """Walkable area learned from the reference poses."""

    enabled: bool = True                 # use the map prior at all
    cell_m: float = positive(0.25)  # grid cell size
    dilate_m: float = non_negative(0.5)  # visited cells are dilated by this radius
    smooth_m: float = non_negative(0.25)  # Gaussian smoothing std of the dilated occupancy
    floor: float = between(0.02, 0, 1, lo_open=True)  # probability ratio off-map / on-map (off the map: unlikely, not forbidden)
    margin_m: float = non_negative(3.0)  # grid extends this far beyond the reference poses


@dataclass(frozen=True)
class PFSection:
    particles: int = at_least(10, 1000)  # number of particles
    resample_ess_frac: float = between(0.5, 0, 1, lo_open=True)  # resample (filterpy systematic) when ESS < this * particles
    init_sigma_m: float = positive(0.5)  # spread of the initial particles around the first frame's candidates
    init_sigma_heading_deg: float = positive(10.0)  # heading spread of the initial particles around those candidates
    init_map_frac: float = between(0.1, 0, 1)  # share of the initial particles drawn uniformly over the map
    reseed_log_ratio: float = -5.0       # lost: log p(z | particles) - log max_k p(z | candidate k) below this
    reseed_patience_s: float = 2.0       # ... for at least this long (or right after a gap)
    reseed_min_inlier_prob: float = between(0.5, 0, 1)  # ... counting only frames whose P(some candidate is right) is at least this
    reseed_fraction: float = between(0.2, 0, 1)  # share of particles re-drawn from the candidates when lost
    reseed_sigma_m: float = positive(0.4)  # position spread of re-seeded particles
    reseed_sigma_heading_deg: float = positive(10.0)  # heading spread of re-seeded particles


@dataclass(frozen=True)
class SmootherSection:
    association: str = "em"              # em (responsibility-weighted candidates) or max-mixture (one candidate)
    iterations: int = at_least(1, 6)  # association rounds: re-associate at the estimate, re-optimize
    tolerance: float = 0.01              # em: stop when no pose moves more than this (m, rad)
    min_responsibility: float = 0.02     # em: frames whose inlier responsibility is below this get no factor
    robust: str = "cauchy"               # kernel on the unary factors: cauchy, huber, tukey or none
    robust_k: float = positive(2.0)  # kernel width, in standard deviations
    max_lm_iterations: int = at_least(1, 10)  # optimizer iterations per round (warm-started; the name is historical)
    optimizer: str = "lm"                # batch smoother's optimizer of each round: lm (Levenberg-Marquardt: each rejected step
                                         # re-eliminates) or dogleg (Powell's trust region, one elimination per iteration; faster)
    optimizer_relative_tol: float = between(1e-4, 0, 1, lo_open=True, hi_open=True)  # a round's optimizer stops when an iteration lowers the error by less than this fraction (dogleg was measured with 1e-3)
    marginals: bool = True               # per-frame covariance from gtsam.Marginals
    min_heading_sigma_deg: float = 1.0   # floor of the between-factor heading std
    sequence_start: bool = True          # also start from the most likely candidate sequence (Viterbi) and keep
                                         # the result with the lower negative log posterior
    sequence_break_prob: float = between(0.05, 0, 1, lo_open=True, hi_open=True)  # Viterbi: probability that consecutive chosen candidates are unrelated
    sequence_select_rounds: int = 3      # rounds run from each start before the better one goes on alone
    sequence_early_drop: bool = True     # a start that cannot catch up with the leader before the last selection round
                                         # goes no further: its objective trails by more than sequence_drop_margin plus
                                         # its last round's gain times the selection rounds left (rounds converge: their gains shrink)
    sequence_drop_margin: float = between(10.0, 0, math.inf)  # that margin (nats)
    speed_mean: bool = True              # between factors' mean: the PF trajectory's local speed ahead (no pull at the ends), not zero
    speed_window_s: float = positive(1.5)  # speed_mean: the local speed is the mean forward speed over +- this long
    motion_prior: str = "between"        # between (a Pose2 between factor per step) or wnoa (constant velocity: a velocity
                                         # state per frame, gtsam.WnoaMotionFactorPose2; not the fixed-lag smoother)
    cv_accel_sigma_mps2: float = positive(0.15)  # wnoa: forward and lateral acceleration noise, sqrt of its power spectral density (m/s^2 per sqrt(Hz))
    cv_yaw_accel_sigma_radps2: float = positive(0.15)  # wnoa: angular acceleration noise, sqrt of its PSD (rad/s^2 per sqrt(Hz))
    cv_lateral_speed_sigma_mps: float = positive(0.15)  # wnoa: prior on each frame's sideways speed (0: a cart rolls along its heading)
    cv_speed_sigma_mps: float = positive(2.0)  # wnoa: weak prior on the forward speed (0) and turn rate (rad/s) of a frame between two gaps (keeps it well-posed)


@dataclass(frozen=True)
class FixedLagSection:
    lag_s: float = positive(5.0)  # smoother window; a frame's estimate is output lag_s after it arrives
    method: str = "incremental"          # incremental (iSAM2 IncrementalFixedLagSmoother) or batch (BatchFixedLagSmoother)


@dataclass(frozen=True)
class UKFSection:
    alpha: float = positive(1.0)  # MerweScaledSigmaPoints alpha (1 with kappa 0: all weights positive)
    beta: float = 2.0                    # MerweScaledSigmaPoints beta
    kappa: float = 0.0                   # MerweScaledSigmaPoints kappa
    gate_chi2: float = positive(16.27)  # Mahalanobis gate (chi-square, 3 dof; 16.27 = 99.9%)
    reset_after_s: float = positive(2.0)  # no gated measurement for this long: re-initialise at the top-1 candidate
    reset_min_inlier_prob: float = between(0.9, 0, 1)  # ... at the first frame whose P(some candidate is right) is at least this
    init_sigma_m: float = positive(1.0)  # initial position std
    init_sigma_heading_deg: float = positive(20.0)  # initial heading std
    init_sigma_speed_mps: float = positive(0.5)  # initial speed std


@dataclass(frozen=True)
class PFConfig:
    motion: MotionConfig = field(default_factory=MotionConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    map: MapConfig = field(default_factory=MapConfig)
    pf: PFSection = field(default_factory=PFSection)


@dataclass(frozen=True)
class SmootherConfig:
    motion: MotionConfig = field(default_factory=MotionConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    map: MapConfig = field(default_factory=MapConfig)
    pf: PFSection = field(default_factory=lambda: PFSection(particles=300))  # initialises the smoother (fewer particles: speed)
    smoother: SmootherSection = field(default_factory=SmootherSection)
    fixedlag: FixedLagSection = field(default_factory=FixedLagSection)


@dataclass(frozen=True)
class UKFConfig:
    motion: MotionConfig = field(default_factory=MotionConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    ukf: UKFSection = field(default_factory=UKFSection)


@dataclass(frozen=True)
class LocalFeatureSection:
    """Local features per image (carttrack/geometry/local_features.py); every key keys the cache."""

    max_keypoints: int = at_least(8, 300)  # strongest SIFT keypoints kept per image
    contrast_threshold: float = positive(0.02)  # SIFT contrastThreshold (OpenCV's default 0.04 finds too few on plain shelves)


@dataclass(frozen=True)
class CameraSection:
    """Pinhole camera at 256x144 (carttrack/geometry/camera.py), scaled for other sizes."""

    calibrate: bool = True               # fit focal_px, yaw_sign and lateral_sign on consecutive reference frames
    focal_px: float = between(140.0, 0, 100000, lo_open=True, hi_open=True)  # focal length in pixels at 256x144 (used when not calibrated)
    yaw_sign: int = -1                   # heading change = yaw_sign * camera yaw (used when not calibrated)
    lateral_sign: int = -1               # floor bearing = heading + lateral_sign * camera bearing (used when not calibrated)
    calibration_pairs: int = at_least(10, 300)  # frame pairs (1 to 4 frames apart) sampled for the calibration
    focal_min_px: float = 90.0           # focal lengths searched by the calibration
    focal_max_px: float = 240.0          # (upper end)


@dataclass(frozen=True)
class VerifySection:
    """Geometric verification of retrieval candidates (carttrack/geometry/verification.py)."""

    top_k: int = at_least(1, 10)  # candidates verified per frame (the first top_k of the localizer's)
    matcher: str = "matmul"              # matmul (one BLAS product per frame for all candidates) or bf (cv2.BFMatcher per pair)
    ratio: float = between(0.8, 0, 1, lo_open=True, hi_open=True)  # Lowe ratio test on RootSIFT distances
    min_matches: int = at_least(5, 12)  # fewer ratio-test matches: the pair is not verified (no RANSAC)
    ransac: str = "usac_fast"            # cv2.findEssentialMat method: usac_fast, usac_default, usac_magsac or ransac
    ransac_threshold_px: float = positive(1.0)  # RANSAC inlier threshold (pixels at 256x144)
    ransac_confidence: float = between(0.999, 0, 1, lo_open=True, hi_open=True)  # RANSAC confidence
    ransac_max_iters: int = at_least(1, 500)  # RANSAC iteration cap
    min_inliers: int = non_negative(20)  # a candidate with at least this many essential-matrix inliers is verified
    min_inlier_ratio: float = between(0.3, 0, 1)  # ... and at least this share of its matches
    max_yaw_deg: float = positive(60.0)  # a relative yaw beyond this is not believed (the pair is not verified)
    static_flow_px: float = non_negative(0.7)  # median match displacement below this: the same view (yaw 0, no bearing)
    min_parallax_px: float = non_negative(1.5)  # median rotation-compensated displacement below this: no bearing
    stop_after_verified: int = non_negative(0)  # stop verifying a frame's candidates after this many verified (0: verify all)
    cluster_radius_m: float = positive(3.0)  # verified candidates within this of the best one refine its pose
    prior_weight: float = positive(30.0)  # weight (in inliers) of the prior at the best verified candidate's position
    max_shift_m: float = positive(2.0)  # a refined position further than this from that candidate is not used


@dataclass(frozen=True)
class VerifyConfig:
    verify: VerifySection = field(default_factory=VerifySection)
    camera: CameraSection = field(default_factory=CameraSection)
    local_features: LocalFeatureSection = field(default_factory=LocalFeatureSection)


@dataclass(frozen=True)
class OdometrySection:
    """Visual odometry between consecutive frames (carttrack/geometry/odometry.py)."""

    ratio: float = between(0.8, 0, 1, lo_open=True, hi_open=True)  # Lowe ratio test on RootSIFT distances
    min_matches: int = at_least(5, 12)  # fewer ratio-test matches: the step is empty (no RANSAC)
    ransac: str = "usac_fast"            # cv2.findEssentialMat method: usac_fast, usac_default, usac_magsac or ransac
    ransac_threshold_px: float = positive(1.0)  # RANSAC inlier threshold (pixels at 256x144)
    ransac_confidence: float = between(0.999, 0, 1, lo_open=True, hi_open=True)  # RANSAC confidence
    ransac_max_iters: int = at_least(1, 500)  # RANSAC iteration cap
    min_inliers: int = non_negative(20)  # fewer essential-matrix inliers: the step is empty
    min_inlier_ratio: float = between(0.3, 0, 1)  # ... or less than this share of the matches: empty
    static_flow_px: float = non_negative(0.7)          # median match displacement below this: a standing cart (rotation 0, no direction)
    min_parallax_px: float = non_negative(1.5)         # median rotation-compensated displacement below this: rotation only, no direction
    max_dt_s: float = positive(1.5)                # a step longer than this (a time gap) is empty
    max_turn_rate_deg_per_s: float = positive(90.0)  # |heading change| beyond this rate times dt: implausible, the step is empty
    calibration_steps: int = at_least(1, 1500)        # consecutive reference steps (evenly sampled) that calibrate the sigmas
    calibration_min_step_m: float = non_negative(0.1)  # the direction's sigma is calibrated on steps moving at least this far
    calibration_bins: int = at_least(1, 6)            # bins of |sin dir| (how sideways a step is) of the sigma fit, at least 30 steps each
    coverage: float = between(0.683, 0, 1, lo_open=True, hi_open=True)              # the sigma of a bin is this quantile of its |error| (0.683: the one-sigma coverage of a normal)
    min_sigma_theta_deg: float = positive(0.05)    # lower bound of the heading-change sigma
    min_sigma_dir_deg: float = positive(1.0)       # lower bound of the direction sigma
    default_sigma_theta_deg: float = positive(1.0)  # heading-change sigma when the reference set calibrates nothing
    default_sigma_dir_deg: float = positive(30.0)  # direction sigma when the reference set calibrates nothing
    metric_step: bool = True             # metric step length from the floor plane (camera height and pitch calibrated on the references)
    floor_min_tan_down: float = between(0.25, 0, 10, lo_open=True)  # floor matches lie at least this far below the optical axis in both frames ((v - cy) / f; 0.25: 14 deg, row 107 of 144)
    floor_threshold_px: float = positive(1.5)  # inlier threshold of the floor-plane fit (pixels at 256x144)
    floor_min_inliers: int = at_least(2, 8)  # fewer floor inliers: the step has no metric length
    pitch_min_deg: float = between(-4.0, -30, 30)  # camera pitch grid of the scale calibration (degrees, positive: looking down)
    pitch_max_deg: float = between(6.0, -30, 30)   # (upper end)
    pitch_step_deg: float = between(1.0, 0, 30, lo_open=True)  # (grid step)
    min_sigma_xy_m: float = positive(0.005)  # lower bound of the metric step's sigma (per axis)
    default_sigma_xy_m: float = positive(0.1)  # metric step sigma when the reference set calibrates nothing


@dataclass(frozen=True)
class OdometryConfig:
    """``configs/odometry.toml``. ``[camera]`` and ``[local_features]`` are the sections of
    ``configs/verify.toml``: with equal values odometry and verification share one
    local-feature cache and one camera calibration."""

    odometry: OdometrySection = field(default_factory=OdometrySection)
    camera: CameraSection = field(default_factory=CameraSection)
    local_features: LocalFeatureSection = field(default_factory=LocalFeatureSection)


CONFIG_CLASSES = {"pf": PFConfig, "smoother": SmootherConfig, "fixedlag": SmootherConfig, "ukf": UKFConfig,
                  "verify": VerifyConfig, "odometry": OdometryConfig}
CONFIG_FILES = {"pf": "pf.toml", "smoother": "smoother.toml", "fixedlag": "smoother.toml", "ukf": "ukf.toml",
                "verify": "verify.toml", "odometry": "odometry.toml"}
CHOICES = {("smoother", "robust"): ("cauchy", "huber", "tukey", "none"),
           ("smoother", "association"): ("em", "max-mixture"),
           ("smoother", "motion_prior"): ("between", "wnoa"),
           ("smoother", "optimizer"): ("dogleg", "lm"),
           ("fixedlag", "method"): ("incremental", "batch"),
           ("verify", "matcher"): ("matmul", "bf"),
           ("verify", "ransac"): ("usac_fast", "usac_default", "usac_magsac", "ransac"),
           ("odometry", "ransac"): ("usac_fast", "usac_default", "usac_magsac", "ransac"),
           ("camera", "yaw_sign"): (-1, 1), ("camera", "lateral_sign"): (-1, 1)}


NUMERIC_LIMIT = 1e6  # every int and float key lies in [-NUMERIC_LIMIT, NUMERIC_LIMIT] unless its field says otherwise


def numeric_range(f: dataclasses.Field) -> tuple[float, float]:
    """The finite range of a numeric config key: ``field(metadata={"range": (lo, hi)})``
    when the field declares one, else the rule for every int and float key,
    ``[-NUMERIC_LIMIT, NUMERIC_LIMIT]`` (so keys added later are bounded too; the
    key's own rule, :func:`between` / :func:`positive` / ..., comes on top)."""
    lo, hi = f.metadata.get("range", (-NUMERIC_LIMIT, NUMERIC_LIMIT))
    return float(lo), float(hi)


def _check_range(path, key: str, f: dataclasses.Field, value) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{path}: key {key!r} must be a finite number, got {value}")
    lo, hi = numeric_range(f)
    if not lo <= value <= hi:
        shown = f"{value:.6g}" if isinstance(value, float) or abs(value) >= 10 ** 15 else str(value)
        raise ConfigError(f"{path}: key {key!r} must lie in [{lo:g}, {hi:g}], got {shown}")


def _check_value(path, key: str, tp, value):
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
    elif tp is str:
        ok = isinstance(value, str)
    else:  # pragma: no cover - only the types above are used
        raise TypeError(tp)
    if not ok:
        raise ConfigError(f"{path}: key {key!r} must be {tp.__name__}, got {type(value).__name__} {value!r}")
    return value


def _build(cls, data: dict, path, prefix: str = ""):
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in known:
            raise ConfigError(f"{path}: unknown key {full!r} (known in "
                              f"{'[' + prefix[:-1] + ']' if prefix else 'the top level'}: {', '.join(known)})")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{path}: {full!r} must be a [{full}] section, got {type(value).__name__}")
            kwargs[key] = _build(tp, value, path, prefix=f"{full}.")
        else:
            value = _check_value(path, full, tp, value)
            if tp in (int, float):
                _check_range(path, full, known[key], value)
                _check_rule(path, full, known[key], value)
            section = prefix[:-1].split(".")[-1] if prefix else ""
            choices = CHOICES.get((section, key))
            if choices and value not in choices:
                raise ConfigError(f"{path}: key {full!r} must be one of {', '.join(map(str, choices))}, got {value!r}")
            kwargs[key] = value
    return cls(**kwargs)


def _validate(cfg, path) -> None:
    """The rules across keys of a tracker config (each key's own rule is on its field)."""
    sm = getattr(cfg, "smoother", None)
    if sm is not None and not 1 <= sm.sequence_select_rounds <= sm.iterations:
        raise ConfigError(f"{path}: key 'smoother.sequence_select_rounds' must lie in [1, smoother.iterations]")


def _validate_verify(cfg, path) -> None:
    """The rules across keys of the verification config."""
    c = cfg.camera
    if not c.focal_min_px < c.focal_max_px:
        raise ConfigError(f"{path}: key 'camera.focal_min_px/focal_max_px' must satisfy 0 < focal_min_px < "
                          "focal_max_px")
    if not c.focal_min_px > 0:
        raise ConfigError(f"{path}: key 'camera.focal_min_px' must be positive")


def _validate_odometry(cfg, path) -> None:
    """The rules across keys of the odometry config (each key's own rule is on its field;
    its [camera] and [local_features] obey verify's)."""
    _validate_verify(VerifyConfig(camera=cfg.camera, local_features=cfg.local_features), path)
    o = cfg.odometry
    if not o.pitch_min_deg <= o.pitch_max_deg:
        raise ConfigError(f"{path}: key 'odometry.pitch_min_deg/pitch_max_deg' must satisfy pitch_min_deg <= "
                          "pitch_max_deg")


def config_class(tracker: str):
    try:
        return CONFIG_CLASSES[tracker]
    except KeyError:
        raise ConfigError(f"tracker {tracker!r} has no config; trackers with one: "
                          f"{', '.join(CONFIG_CLASSES)}") from None


def default_config_path(tracker: str) -> Path:
    """The repository's ``configs/NAME.toml`` for a tracker (fixedlag shares smoother.toml).
    It documents every key and mirrors the dataclass defaults, which are canonical: an
    installed package needs no config file."""
    config_class(tracker)
    return Path(__file__).resolve().parent.parent / "configs" / CONFIG_FILES[tracker]


def parse_config(tracker: str, data: dict, path: str | Path = "<config>"):
    cls = config_class(tracker)
    cfg = _build(cls, data, path)
    if cls is VerifyConfig:
        _validate_verify(cfg, path)
    elif cls is OdometryConfig:
        _validate_odometry(cfg, path)
    else:
        _validate(cfg, path)
    return cfg


def load_config(tracker: str, path: str | Path | None = None):
    """The config of ``tracker`` from ``path`` (TOML), or the defaults when ``path`` is None."""
    if path is None:
        return parse_config(tracker, {}, "<defaults>")
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read config file: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return parse_config(tracker, data, path)


def config_hash(cfg) -> str:
    """Short stable hash of every setting (independent of how the config was loaded)."""
    return stable_hash({"class": type(cfg).__name__, **asdict(cfg)})[:12]
