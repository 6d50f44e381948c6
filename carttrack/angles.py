"""Every angle convention of carttrack lives here.

Headings are in radians, counter-clockwise from the +x axis of the floor plane, and
``(u, v) = (cos heading, sin heading)`` is the unit heading vector of the EgoCart
lists. Wrapped angles lie in [-pi, pi).
"""
from __future__ import annotations

import numpy as np


_TWO_PI = 2.0 * np.pi
_WRAP_FAST_MIN = 32  # arrays at least this long take the in-range fast path


def wrap_rad(angle_rad):
    """Wrap angles to [-pi, pi): ``(a + pi) % 2 pi - pi``.

    Arrays take a fast path with the same result bit for bit: ``%`` (numpy's float
    remainder, ~10x slower than a subtraction) is applied only to the elements whose
    ``a + pi`` lies outside ``[0, 2 pi)``; for the others it is the identity (``fmod``
    is exact), so they need only the two additions. NaN and inf go through ``%`` as before."""
    a = np.asarray(angle_rad, dtype=float)
    if a.ndim == 0 or a.size < _WRAP_FAST_MIN:
        out = (a + np.pi) % _TWO_PI - np.pi
        return float(out) if out.ndim == 0 else out
    s = a + np.pi
    bad = ~((s >= 0.0) & (s < _TWO_PI))  # out of range, NaN and inf
    if bad.any():
        s[bad] %= _TWO_PI
    s -= np.pi
    return s


def angle_diff_rad(a_rad, b_rad):
    """Signed smallest difference a - b, wrapped to [-pi, pi)."""
    return wrap_rad(np.asarray(a_rad, dtype=float) - np.asarray(b_rad, dtype=float))


def heading_from_uv(u, v):
    """Heading (rad) of the vector (u, v)."""
    return np.arctan2(np.asarray(v, dtype=float), np.asarray(u, dtype=float))


def circular_mean_rad(angles_rad, weights=None, axis=None):
    """Weighted circular mean of angles (rad)."""
    a = np.asarray(angles_rad, dtype=float)
    w = np.ones_like(a) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), a.shape)
    s = np.sum(w * np.sin(a), axis=axis)
    c = np.sum(w * np.cos(a), axis=axis)
    return np.arctan2(s, c)
