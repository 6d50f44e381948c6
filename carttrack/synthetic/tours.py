"""The cart tours: ground-truth poses of every generated frame (:class:`FramePose`,
:func:`store_poses`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..data import FRAME_RATE_HZ, FRAME_STEP, frame_name
from .config import _S_TRAJ, SyntheticConfig, _rng, _SizeSpec
from .floorplan import (
    _AISLE_X,
    _BOTTOM_Y,
    _EAST_X,
    _FRONT_Y,
    _LANE_END_Y,
    _LANE_X,
    _N_AISLES,
    _PASSAGE_X,
    _PRODUCE_LANE_X,
    _SOUTH_Y,
    _TOP_Y,
    _WEST_X,
    zone_of,
)


@dataclass(frozen=True)
class FramePose:
    """Ground-truth pose of one generated frame (labelled or not)."""

    name: str
    video: int
    frame: int  # on the 60 Hz clock
    x: float
    y: float
    heading: float  # radians from +x, counter-clockwise
    zone: int
    labelled: bool

    @property
    def t(self) -> float:
        return self.frame / FRAME_RATE_HZ

    @property
    def u(self) -> float:
        return math.cos(self.heading)

    @property
    def v(self) -> float:
        return math.sin(self.heading)


def _tour(name: str) -> np.ndarray:
    """Waypoints (n, 2) of a closed cart tour (forward direction of travel).

    ``"full"``: the whole store -- up the west corridor, a serpentine through
    every aisle, through the produce section, down the fridge wall, along the
    south-east corridor, past the deli and the checkouts (into a checkout lane
    to the exit and back) and back to the west corridor (~120 m).
    ``"west"``: a loop around the second gondola, through aisles 0 and 1 (~21 m).
    """
    if name == "west":
        a0, a1 = _AISLE_X[0], _AISLE_X[1]
        return np.array([(a0, _TOP_Y), (a0, _BOTTOM_Y), (a1, _BOTTOM_Y), (a1, _TOP_Y)], np.float64)
    if name != "full":
        raise ValueError(f"unknown tour {name!r}")
    assert _N_AISLES % 2 == 1  # the serpentine starts at the top of aisle 0 and ends at the bottom of the last
    pts = [(_WEST_X, _FRONT_Y), (_WEST_X, _TOP_Y)]
    for i, ax in enumerate(_AISLE_X):
        ends = (_TOP_Y, _BOTTOM_Y) if i % 2 == 0 else (_BOTTOM_Y, _TOP_Y)
        pts += [(ax, ends[0]), (ax, ends[1])]
    lane = _LANE_X[1]
    pts += [
        (_PRODUCE_LANE_X, _BOTTOM_Y),
        (_PRODUCE_LANE_X, _TOP_Y),
        (_EAST_X, _TOP_Y),
        (_EAST_X, _SOUTH_Y),
        (_PASSAGE_X, _SOUTH_Y),
        (_PASSAGE_X, _FRONT_Y),
        (lane, _FRONT_Y),
        (lane, _LANE_END_Y),  # a dead end by the exit: the cart turns on the spot and comes back
        (lane, _FRONT_Y),
    ]
    return np.array(pts, np.float64)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


_TURN_RATE_DEG = (45.0, 100.0)  # on-the-spot turns, degrees per second
_JITTER = 0.2  # per-video offset of every waypoint, metres (each coordinate)


def _keyframes(rng: np.random.Generator, tour: np.ndarray, reverse: bool, speeds: tuple[float, float]) -> np.ndarray:
    """Piecewise-linear (t, x, y, theta) keyframes of one lap of ``tour``.

    The lap starts at a random point of the loop and ends there; the cart
    turns on the spot at the waypoints, walks at a random speed per stretch,
    and sometimes stops (at a waypoint, or part-way; always once in the first
    stretch).
    """
    pts = tour[::-1] if reverse else tour
    pts = pts + rng.uniform(-_JITTER, _JITTER, pts.shape)
    n = len(pts)
    seg = np.roll(pts, -1, axis=0) - pts
    lens = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(lens)])
    s0 = rng.uniform(0.0, cum[-1])
    i = min(int(np.searchsorted(cum, s0, side="right")) - 1, n - 1)
    f0 = min(max((s0 - cum[i]) / lens[i], 0.02), 0.98)
    start = pts[i] + f0 * seg[i]
    targets = [pts[(i + 1 + k) % n] for k in range(n)] + [start]

    pos = start.copy()
    theta = math.atan2(seg[i, 1], seg[i, 0])
    t = 0.0
    keys = [(t, pos[0], pos[1], theta)]
    for j, target in enumerate(targets):
        first = j == 0
        dist = float(np.hypot(*(target - pos)))
        if dist < 1e-6:
            continue
        # turn on the spot towards the next waypoint
        new_theta = math.atan2(target[1] - pos[1], target[0] - pos[0])
        dth = _wrap(new_theta - theta)
        if abs(dth) > 1e-9:
            t += abs(dth) / math.radians(rng.uniform(*_TURN_RATE_DEG))
            theta += dth
            keys.append((t, pos[0], pos[1], theta))
        # optional stop at the waypoint
        if not first and rng.random() < 0.08:
            t += rng.uniform(1.5, 4.0)
            keys.append((t, pos[0], pos[1], theta))
        # move, possibly with a stop part-way (always in the first stretch)
        speed = rng.uniform(*speeds)
        if first or (dist > 2.0 and rng.random() < 0.15):
            f = rng.uniform(0.15, 0.5) if first else rng.uniform(0.2, 0.8)
            mid = pos + f * (target - pos)
            t += f * dist / speed
            keys.append((t, mid[0], mid[1], theta))
            t += rng.uniform(1.5, 5.0)
            keys.append((t, mid[0], mid[1], theta))
            speed = rng.uniform(*speeds)
            t += (1 - f) * dist / speed
        else:
            t += dist / speed
        keys.append((t, target[0], target[1], theta))
        pos = np.array(target, np.float64)
    return np.array(keys, np.float64)


def _reverse_tours(spec: "_SizeSpec", rng_for) -> dict[int, bool]:
    """Direction of travel of each video: the labelled videos alternate (so that
    every held-out labelled video has references going both ways), the others
    are random."""
    labelled = [v for v in spec.videos if v not in spec.unlabelled]
    out = {v: bool(r % 2) for r, v in enumerate(labelled)}
    for v in spec.videos:
        if v not in out:
            out[v] = bool(rng_for(v).random() < 0.5)
    return out


@lru_cache(maxsize=8)
def _poses_cached(config: SyntheticConfig) -> tuple[FramePose, ...]:
    spec = config.spec
    tour = _tour(spec.tour)
    reverse = _reverse_tours(spec, lambda v: _rng(config, _S_TRAJ, v, 1))
    poses: list[FramePose] = []
    for video in spec.videos:
        rng = _rng(config, _S_TRAJ, video)
        keys = _keyframes(rng, tour, reverse[video], spec.speed)
        step = FRAME_STEP / FRAME_RATE_HZ  # seconds between kept frames
        total = int(math.floor(keys[-1, 0] / step)) + 1  # frames of the lap on the 3 fps clock
        n_gaps = int(rng.integers(spec.n_gaps[0], spec.n_gaps[1] + 1))
        gap_frames = [max(1, int(round(rng.uniform(*spec.gap_seconds) / step))) for _ in range(n_gaps)]
        kept = total - sum(gap_frames)
        cuts = np.sort(rng.choice(np.arange(3, kept - 3), size=n_gaps, replace=False))
        keep_idx: list[int] = []
        pos, start = 0, 0
        for c, g in zip(cuts, gap_frames):
            keep_idx.extend(range(pos, pos + int(c) - start))
            pos += int(c) - start + g
            start = int(c)
        keep_idx.extend(range(pos, pos + kept - start))
        assert len(keep_idx) == kept and keep_idx[-1] < total
        frame0 = FRAME_STEP * int(rng.integers(50, 1500))
        idx = np.asarray(keep_idx)
        ts = idx * step
        xs = np.interp(ts, keys[:, 0], keys[:, 1])
        ys = np.interp(ts, keys[:, 0], keys[:, 2])
        th = np.interp(ts, keys[:, 0], keys[:, 3])
        labelled = video not in spec.unlabelled
        for i, fi in enumerate(idx):
            frame = frame0 + int(fi) * FRAME_STEP
            x, y, h = float(xs[i]), float(ys[i]), float(_wrap(th[i]))
            poses.append(FramePose(frame_name(video, frame), video, frame, x, y, h, zone_of(x, y), labelled))
    return tuple(poses)


def store_poses(config: SyntheticConfig) -> list[FramePose]:
    """Ground-truth poses of every frame of the store (also of the unlabelled videos).

    Cheap (no rendering) and identical to what :func:`generate_store` writes.
    """
    return list(_poses_cached(config))
