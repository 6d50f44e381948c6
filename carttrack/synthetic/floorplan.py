"""The floor plan of the synthetic store: aisles, gondolas, corridors, special areas, the
obstacles (:func:`store_map`), free space (:func:`is_free`) and the zones (:func:`zone_of`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from .config import _X0, _X1, _Y0, _Y1, SHELF_HEIGHT, SyntheticConfig

# The floor plan (metres; x east, y north).  It is compact so that one cart
# tour through every aisle and every special area is ~120 m long, like a real
# EgoCart video that covers nearly the whole store:
#
#   north wall (perimeter shelving, posters)                        y = 6.0
#   ---- north corridor ----------------------------------------   y = 4.6
#   W |g0| a0 |g1| a1 |g2| a2 |g3| a3 |g4| a4 |g5| produce  [isl]  E   gondolas y -2.5..3.5
#   e |  |    |  |    |  |    |  |    |  |    |  |  lane    [isl]  a
#   s ---- south corridor of the aisles ------------------------   y = -3.4
#   t ---- front corridor ------------------------- |          s   y = -4.4
#     [co] lane [co] lane [co]  [ deli counter ]  pass [fridges] t
#     exit / windows                                  -- corridor --   y = -8.15
#   south wall (windows, entrance, posters)                          y = -9.5
_AISLE_PITCH = 2.5
_N_AISLES = 5
_AISLE_X = tuple(-8.0 + _AISLE_PITCH * i for i in range(_N_AISLES))  # aisle centre lines
_GONDOLA_X = tuple(x - _AISLE_PITCH / 2 for x in _AISLE_X) + (_AISLE_X[-1] + _AISLE_PITCH / 2,)
_GONDOLA_DEPTH = 0.9
_GONDOLA_Y = (-2.5, 3.5)
_GONDOLA_LEN = _GONDOLA_Y[1] - _GONDOLA_Y[0]
# Aisle design types: aisles with the same type are twins (same shelf designs,
# except one re-stocked bay on about half of the faces).  Twins: (0, 4), (1, 3);
# they are an even number of aisles apart, so a serpentine tour walks both
# twins in the same direction.
_AISLE_TYPES = (0, 1, 2, 1, 0)
_BOTTOM_Y = -3.4  # corridor just south of the aisles
_TOP_Y = 4.6  # corridor north of the aisles
_FRONT_Y = -4.4  # corridor in front of the checkouts and the deli
_WEST_X = -10.75  # west corridor
_PRODUCE_LANE_X = 4.7  # lane between the last gondola and the produce islands
_EAST_X = 8.7  # east corridor, along the fridge wall
_SOUTH_Y = -8.15  # south-east corridor, between the fridge run and the south wall
_CHECKOUT_X = (-10.0, -7.5, -5.0)
_LANE_X = (-8.75, -6.25)  # checkout lanes, ending by the exit
_CHECKOUT_Y = (-7.5, -5.5)
_LANE_END_Y = -8.6
_PRODUCE = ((5.7, -2.2, 7.7, 0.4), (5.7, 1.2, 7.7, 3.8))  # produce islands (x0, y0, x1, y1)
_FRIDGE_RUN = (3.4, -6.8, 7.7, -5.8)
_DELI = (-3.5, -9.5, 1.5, -5.5)
_PASSAGE_X = 2.45  # between the deli and the fridge run


@dataclass(frozen=True)
class Obstacle:
    """An axis-aligned obstacle of the floor plan (metres)."""

    x0: float
    y0: float
    x1: float
    y1: float
    height: float
    kind: str  # "shelf", "checkout", "produce", "fridge", "deli"

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (self.x0 - margin <= x <= self.x1 + margin) and (self.y0 - margin <= y <= self.y1 + margin)


@lru_cache(maxsize=1)
def _obstacles_cached() -> tuple[Obstacle, ...]:
    obs: list[Obstacle] = []
    for gx in _GONDOLA_X:
        obs.append(
            Obstacle(gx - _GONDOLA_DEPTH / 2, _GONDOLA_Y[0], gx + _GONDOLA_DEPTH / 2, _GONDOLA_Y[1], SHELF_HEIGHT, "shelf")
        )
    for cx in _CHECKOUT_X:
        obs.append(Obstacle(cx - 0.35, _CHECKOUT_Y[0], cx + 0.35, _CHECKOUT_Y[1], 0.95, "checkout"))
    for px0, py0, px1, py1 in _PRODUCE:
        obs.append(Obstacle(px0, py0, px1, py1, 0.9, "produce"))
    obs.append(Obstacle(*_FRIDGE_RUN, 1.8, "fridge"))
    obs.append(Obstacle(*_DELI, 2.6, "deli"))
    return tuple(obs)


def _obstacles() -> list[Obstacle]:
    return list(_obstacles_cached())


def store_map(config: SyntheticConfig | None = None) -> list[Obstacle]:
    """The obstacles (shelves, checkouts, produce islands, ...) of the floor plan.

    The floor plan is the same for every seed and size (the small size just
    tours a part of it); ``config`` is accepted so that callers need not care.
    The walls are :data:`STORE_BOUNDS`.
    """
    return _obstacles()


def aisle_centres() -> tuple[float, ...]:
    """x of the centre line of each aisle (they run along y), west to east."""
    return _AISLE_X


def twin_aisles() -> list[tuple[int, int]]:
    """Pairs of aisle indices whose shelves share the same design (aliasing)."""
    pairs = []
    for i in range(_N_AISLES):
        for j in range(i + 1, _N_AISLES):
            if _AISLE_TYPES[i] == _AISLE_TYPES[j]:
                pairs.append((i, j))
    return pairs


def is_free(x: float, y: float, margin: float = 0.0) -> bool:
    """True when (x, y) is inside the walls and outside every obstacle (with ``margin``)."""
    if not (_X0 + margin <= x <= _X1 - margin and _Y0 + margin <= y <= _Y1 - margin):
        return False
    return not any(o.contains(x, y, margin) for o in _obstacles_cached())


_ZONE_SPLIT_X = -4.0  # checkouts / front corridor west of it, deli and the rest east of it


def zone_of(x: float, y: float) -> int:
    """Zone id 0..15 of a floor position (16 zones, as in EgoCart).

    0-4: the five aisles (west to east), 5: west corridor, 6/7: north corridor
    (west / east half), 8: produce lane and islands, 9/10: east corridor (north
    / south part, along the fridge wall), 11: front corridor by the checkouts,
    12: corridors south of the aisles (east part, by the deli), 13: checkouts
    and exit, 14: deli passage, 15: south-east corridor by the fridge run.
    """
    g_west = _GONDOLA_X[0] - _GONDOLA_DEPTH / 2
    g_east = _GONDOLA_X[-1] + _GONDOLA_DEPTH / 2
    produce_east = max(p[2] for p in _PRODUCE)
    if y >= _GONDOLA_Y[1]:
        return 6 if x < _AISLE_X[_N_AISLES // 2] + _AISLE_PITCH / 2 else 7
    if x >= produce_east:
        return 9 if y >= _FRONT_Y else 10
    if y >= _GONDOLA_Y[0]:
        if x < g_west:
            return 5
        if x <= g_east:
            i = int(math.floor((x - (_AISLE_X[0] - _AISLE_PITCH / 2)) / _AISLE_PITCH))
            return min(max(i, 0), _N_AISLES - 1)
        return 8
    if y >= _CHECKOUT_Y[1]:
        return 11 if x < _ZONE_SPLIT_X else 12
    if x < _ZONE_SPLIT_X:
        return 13
    if x < _FRIDGE_RUN[0]:
        return 14
    return 15
