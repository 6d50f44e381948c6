"""Synthetic stores, cart trajectories and retrieval-like measurements (seeded).

For tests and benchmarks that must not need the real data:

* :func:`make_store`: parallel aisles joined by two cross corridors, with reference
  poses every ``spacing_m`` along every aisle in both directions (the "map");
* :func:`simulate_trajectory`: a cart pushed along the corridors at about 0.6 m/s
  with stops, turns on the spot, 3 fps EgoCart frame names and optional time gaps
  (during which the cart may be carried elsewhere: a kidnap);
* :func:`simulate_measurements`: top-K candidates per frame: inliers near the true
  pose (Gaussian noise) with high similarity, random outliers elsewhere in the store,
  optional aliasing (a consistent wrong candidate from a twin aisle, ranked first
  with a higher score), optional per-candidate covariance (a regression localizer).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from carttrack.angles import wrap_rad
from carttrack.data import Video
from carttrack.measurement import Measurements

FRAME_STEP = 20  # 60 Hz clock, every 20th frame: 3 fps


@dataclass
class Store:
    ref_pos_m: np.ndarray
    ref_heading_rad: np.ndarray
    aisle_y_m: np.ndarray
    x_range_m: tuple[float, float]


def make_store(n_aisles: int = 4, aisle_gap_m: float = 6.0, length_m: float = 20.0, spacing_m: float = 0.2) -> Store:
    """Aisles along x at y = 0, 6, 12, ... joined by corridors at both ends."""
    ys = np.arange(n_aisles) * aisle_gap_m
    x0, x1 = -length_m / 2, length_m / 2
    pos, head = [], []
    xs = np.arange(x0, x1 + 1e-9, spacing_m)
    for y in ys:
        for h in (0.0, math.pi):
            pos.append(np.column_stack([xs, np.full_like(xs, y)]))
            head.append(np.full(len(xs), h))
    yc = np.arange(ys[0], ys[-1] + 1e-9, spacing_m)
    for x in (x0, x1):
        for h in (math.pi / 2, -math.pi / 2):
            pos.append(np.column_stack([np.full_like(yc, x), yc]))
            head.append(np.full(len(yc), h))
    return Store(np.concatenate(pos), wrap_rad(np.concatenate(head)), ys, (x0, x1))


@dataclass
class SimTrajectory:
    names: list[str]
    frame: np.ndarray
    t_s: np.ndarray
    pos_m: np.ndarray
    heading_rad: np.ndarray

    def video(self, video_id: int = 1) -> Video:
        return Video(video_id, list(self.names), self.frame.copy(), [], self.pos_m.copy(), self.heading_rad.copy())


def _waypoint_path(store: Store, rng: np.random.Generator, n_legs: int) -> list[np.ndarray]:
    """A corridor walk: along an aisle to one end, along the cross corridor, into another aisle..."""
    x0, x1 = store.x_range_m
    a = int(rng.integers(len(store.aisle_y_m)))
    side = int(rng.integers(2))
    pts = [np.array([x0 if side == 0 else x1, store.aisle_y_m[a]])]
    for _ in range(n_legs):
        side = 1 - side
        pts.append(np.array([x0 if side == 0 else x1, store.aisle_y_m[a]]))
        b = int(rng.integers(len(store.aisle_y_m) - 1))
        a = b if b < a else b + 1
        pts.append(np.array([x0 if side == 0 else x1, store.aisle_y_m[a]]))
    return pts


def simulate_trajectory(store: Store, n_frames: int, rng: np.random.Generator, speed_mps: float = 0.6,
                        stop_prob: float = 0.01, stop_frames: int = 15, gaps: list[tuple[int, float]] | None = None,
                        kidnaps: dict[int, np.ndarray] | None = None, video_id: int = 1,
                        start_frame: int = 1000) -> SimTrajectory:
    """``n_frames`` frames at 3 fps along the corridors. ``gaps``: (frame index, seconds)
    pairs: that many seconds of frames are missing before that index. ``kidnaps``:
    frame index -> new (x, y) position from which the walk continues (use with a gap)."""
    gaps = dict(gaps or [])
    kidnaps = kidnaps or {}
    pts = _waypoint_path(store, rng, n_legs=max(4, n_frames // 40))
    seg = 0
    p = pts[0].astype(float).copy()
    pos, head, frames = [], [], []
    f = start_frame
    h = math.atan2(*(pts[1] - pts[0])[::-1])
    stop_left = 0
    dt = FRAME_STEP / 60.0
    for i in range(n_frames):
        if i in gaps:
            f += int(round(gaps[i] * 60.0 / FRAME_STEP)) * FRAME_STEP
        if i in kidnaps:
            p = np.asarray(kidnaps[i], float).copy()
            # continue along the nearest aisle from there
            a = int(np.argmin(np.abs(store.aisle_y_m - p[1])))
            p[1] = store.aisle_y_m[a]
            x0, x1 = store.x_range_m
            end = np.array([x1 if p[0] < 0 else x0, p[1]])
            pts = [p.copy(), end] + _waypoint_path(store, rng, n_legs=max(4, n_frames // 40))[1:]
            seg = 0
        if stop_left > 0:
            stop_left -= 1
        elif rng.random() < stop_prob:
            stop_left = stop_frames
        else:
            step = speed_mps * dt * (1.0 + 0.1 * rng.standard_normal())
            while step > 0 and seg + 1 < len(pts):
                d = pts[seg + 1] - p
                L = float(np.hypot(*d))
                if L < 1e-9:
                    seg += 1
                    continue
                h_target = math.atan2(d[1], d[0])
                if abs(wrap_rad(h_target - h)) > 1e-3:  # turn on the spot, at most 20 deg per frame
                    turn = float(np.clip(wrap_rad(h_target - h), -math.pi / 9, math.pi / 9))
                    h = float(wrap_rad(h + turn))
                    step = 0.0
                    break
                mv = min(step, L)
                p = p + d / L * mv
                step -= mv
                if mv >= L - 1e-12:
                    seg += 1
            if seg + 1 >= len(pts):
                pts = [p.copy()] + _waypoint_path(store, rng, n_legs=4)[1:]
                seg = 0
        pos.append(p.copy())
        head.append(h)
        frames.append(f)
        f += FRAME_STEP
    frames = np.array(frames, dtype=np.int64)
    names = [f"{video_id}L{fr:06d}.jpg" for fr in frames]
    return SimTrajectory(names, frames, frames / 60.0, np.array(pos), wrap_rad(np.array(head)))


def simulate_measurements(traj: SimTrajectory, store: Store, rng: np.random.Generator, k: int = 5,
                          sigma_pos_m: float = 0.3, sigma_heading_rad: float = math.radians(5),
                          outlier_prob: float = 0.05, alias: tuple[int, int, np.ndarray] | None = None,
                          with_cov: bool = False, inlier_score: float = 0.92, outlier_score: float = 0.85,
                          source: str = "sim") -> Measurements:
    """Top-k candidates per frame. A frame is an outlier frame with ``outlier_prob``:
    all its candidates are random reference poses (lower scores). Otherwise its
    candidates are the true pose plus noise, sorted by a score that falls with rank.
    ``alias = (start, stop, offset)``: on frames [start, stop) the rank-0 candidate is
    the true pose shifted by ``offset`` (a twin aisle) with a higher score than the
    true candidates (still present at ranks 1..k-1). ``with_cov``: one candidate per
    frame with its covariance (a regression localizer)."""
    n = len(traj.t_s)
    kk = 1 if with_cov else k
    pos = np.zeros((n, kk, 2))
    head = np.zeros((n, kk))
    score = np.zeros((n, kk))
    for i in range(n):
        if rng.random() < outlier_prob:
            j = rng.integers(0, len(store.ref_pos_m), kk)
            pos[i] = store.ref_pos_m[j]
            head[i] = store.ref_heading_rad[j]
            score[i] = np.sort(outlier_score + 0.02 * rng.standard_normal(kk))[::-1]
        else:
            pos[i] = traj.pos_m[i] + sigma_pos_m * rng.standard_normal((kk, 2))
            head[i] = traj.heading_rad[i] + sigma_heading_rad * rng.standard_normal(kk)
            score[i] = inlier_score - 0.004 * np.arange(kk) + 0.005 * rng.standard_normal(kk)
            score[i] = np.sort(score[i])[::-1]
    if alias is not None:
        a, b, off = alias
        for i in range(a, min(b, n)):
            pos[i, 0] = traj.pos_m[i] + np.asarray(off, float) + 0.1 * rng.standard_normal(2)
            head[i, 0] = traj.heading_rad[i]
            score[i, 0] = score[i, 1:].max() + 0.02 if kk > 1 else score[i, 0] + 0.02
    cov = None
    if with_cov:
        cov = np.tile(np.diag([sigma_pos_m ** 2, sigma_pos_m ** 2, sigma_heading_rad ** 2]), (n, 1, 1, 1))
    return Measurements(tuple(traj.names), traj.t_s.copy(), pos, wrap_rad(head), score, np.ones((n, kk), bool),
                        cov, None, source)


def calibration_pairs(store: Store, rng: np.random.Generator, n_videos: int = 3, n_frames: int = 300,
                      **meas_kw) -> list[tuple[Measurements, Video]]:
    """Labelled (measurements, video) pairs from the same simulator, for calibration."""
    out = []
    for v in range(n_videos):
        tr = simulate_trajectory(store, n_frames, rng, video_id=10 + v)
        out.append((simulate_measurements(tr, store, rng, **meas_kw), tr.video(10 + v)))
    return out


def simulate_odometry(traj: SimTrajectory, rng: np.random.Generator, sigma_theta_rad: float = math.radians(0.5),
                      sigma_dir_rad: float = math.radians(5.0), outlier_prob: float = 0.0, direction: bool = True,
                      metric_sigma_m: float | None = None, coherence_s: float = 2.0):
    """Visual-odometry-like steps from the true trajectory: the heading change plus
    Gaussian noise, the direction of the displacement in the earlier pose's frame (where
    the cart moved at least 5 cm; none for a standing cart), or with ``metric_sigma_m``
    the metric displacement; nothing across a time gap (> ``coherence_s``). With
    ``outlier_prob`` a step is a gross failure: its heading change is off by 0.5-2.5 rad
    (either sign) and its direction uniform. Returns the Odometry and the outlier mask."""
    from carttrack.odometry import Odometry
    n = len(traj.t_s)
    od = Odometry.empty(n, "sim")
    dth, sth = od.dtheta_rad.copy(), od.sigma_theta_rad.copy()
    dpos, sxy = od.dpos_m.copy(), od.sigma_xy_m.copy()
    dr, sdr = od.dir_rad.copy(), od.sigma_dir_rad.copy()
    bad = np.zeros(n, bool)
    for i in range(1, n):
        if traj.t_s[i] - traj.t_s[i - 1] > coherence_s:
            continue
        h0 = traj.heading_rad[i - 1]
        d = traj.pos_m[i] - traj.pos_m[i - 1]
        fwd, lat = math.cos(h0) * d[0] + math.sin(h0) * d[1], -math.sin(h0) * d[0] + math.cos(h0) * d[1]
        dth[i] = wrap_rad(traj.heading_rad[i] - h0) + sigma_theta_rad * rng.standard_normal()
        sth[i] = sigma_theta_rad
        if metric_sigma_m is not None:
            dpos[i] = (fwd + metric_sigma_m * rng.standard_normal(), lat + metric_sigma_m * rng.standard_normal())
            sxy[i] = metric_sigma_m
        elif direction and math.hypot(fwd, lat) >= 0.05:
            dr[i] = math.atan2(lat, fwd) + sigma_dir_rad * rng.standard_normal()
            sdr[i] = sigma_dir_rad
        if rng.random() < outlier_prob:
            bad[i] = True
            dth[i] += rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 2.5)
            if np.isfinite(dr[i]):
                dr[i] = rng.uniform(-math.pi, math.pi)
    return Odometry(dth, sth, dpos, sxy, dr, sdr, "sim"), bad


def store_context(store: Store, seed: int = 123, **pair_kwargs):
    """The trackers' StoreContext of the test store: its reference poses and two simulated
    calibration videos of 300 frames (5 % outliers; ``pair_kwargs`` go to calibration_pairs)."""
    from carttrack.trackers import StoreContext
    rng = np.random.default_rng(seed)
    pairs = calibration_pairs(store, rng, n_videos=2, n_frames=300, outlier_prob=0.05, **pair_kwargs)
    return StoreContext(store.ref_pos_m, store.ref_heading_rad, pairs, None, 0)
