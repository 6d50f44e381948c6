"""Where the particle filter's particles come from: the first frame, and a lost filter.

:class:`CandidateInitiator` draws particles around a frame's candidates (by their
mixture weights, with a position and heading spread and a speed uniform in
``[0, 0.7 speed_max]``) and, for the first frame, ``init_map_frac`` of them over the
store map (uniform over the measurements' bounding box when there is no map). The
particle filter asks it for the initial set and for the particles it re-draws when it
is lost (sensor resetting, :class:`carttrack.trackers.pf.ParticleFilter`).
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from ..config import MotionConfig, PFSection
from ..measurement import Measurements
from .common import measurement_bounds
from .map_prior import MapPrior
from .measurement_models import FrameTerms


class Initiator(Protocol):
    def initial(self, terms: FrameTerms, meas: Measurements, rng: np.random.Generator) -> np.ndarray: ...

    def reseed(self, terms: FrameTerms, i: int, n: int, rng: np.random.Generator) -> np.ndarray: ...


class CandidateInitiator:
    def __init__(self, pf: PFSection, motion: MotionConfig, map_prior: MapPrior):
        self.pf = pf
        self.motion = motion
        self.map = map_prior

    def from_candidates(self, terms: FrameTerms, i: int, n: int, rng, sigma_m: float, sigma_h: float) -> np.ndarray:
        """``n`` particles (n, 4) around frame i's candidates, drawn by their weights."""
        w = terms.weights(i)
        k = rng.choice(len(w), size=n, p=w)
        out = np.empty((n, 4))
        out[:, :2] = terms.pos_m[i, k] + rng.standard_normal((n, 2)) * sigma_m
        out[:, 2] = terms.heading_rad[i, k] + rng.standard_normal(n) * sigma_h
        out[:, 3] = rng.uniform(0.0, 0.7 * self.motion.speed_max_mps, n)
        return out

    def initial(self, terms: FrameTerms, meas: Measurements, rng) -> np.ndarray:
        pc = self.pf
        n = pc.particles
        n_map = int(round(pc.init_map_frac * n))
        x = self.from_candidates(terms, 0, n - n_map, rng, pc.init_sigma_m, math.radians(pc.init_sigma_heading_deg))
        if n_map:
            mp = self.map if not self.map.is_flat else MapPrior.flat(measurement_bounds(meas))
            m = np.empty((n_map, 4))
            m[:, :2] = mp.sample(n_map, rng)
            m[:, 2] = rng.uniform(-np.pi, np.pi, n_map)
            m[:, 3] = rng.uniform(0.0, 0.7 * self.motion.speed_max_mps, n_map)
            x = np.concatenate([x, m])
        return x

    def reseed(self, terms: FrameTerms, i: int, n: int, rng) -> np.ndarray:
        """``n`` particles re-drawn from frame i's candidates (``reseed_sigma_m``,
        ``reseed_sigma_heading_deg``)."""
        return self.from_candidates(terms, i, n, rng, self.pf.reseed_sigma_m,
                                    math.radians(self.pf.reseed_sigma_heading_deg))
