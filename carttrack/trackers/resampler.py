"""Resampling of a particle set, driven by an explicit random generator.

:class:`SystematicResampler` is filterpy's systematic resampling
(``filterpy.monte_carlo.systematic_resample``: one uniform offset, ``N`` positions
``(u + arange(N)) / N`` 1/N apart, each mapped to the first particle whose cumulative
weight exceeds it), with the offset drawn from the resampler's own
``np.random.Generator`` instead of numpy's global legacy RNG (which filterpy's function
reads and no caller can pass). The mapping is filterpy's loop as one ``searchsorted``
(a test checks the two agree index for index). No global state is read or written.

:func:`legacy_stream` gives the generator that reproduces ``np.random.seed(seed)``
followed by ``np.random.random()`` calls (MT19937 with numpy's legacy seeding): the
particle filter seeds its resampler that way, so its numbers are those of the earlier
global-RNG version.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np


class Resampler(Protocol):
    def __call__(self, weights: np.ndarray) -> np.ndarray: ...


def legacy_stream(seed: int) -> np.random.Generator:
    """A Generator whose ``random()`` draws equal ``np.random.seed(seed); np.random.random()``."""
    bg = np.random.MT19937()
    bg.state = {"bit_generator": "MT19937",
                "state": np.random.RandomState(int(seed) % (2 ** 32)).get_state(legacy=False)["state"]}
    return np.random.Generator(bg)


class SystematicResampler:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def __call__(self, weights: np.ndarray) -> np.ndarray:
        """Indexes (N,) of the resampled particles for (unnormalised) weights (N,)."""
        w = np.asarray(weights, float)
        w = w / w.sum()
        w[-1] += 1e-12  # the last cumulative weight must reach every position (rounding)
        n = len(w)
        ar = self.__dict__.get("_arange")
        if ar is None or len(ar) != n:
            ar = self._arange = np.arange(n)
        positions = (self.rng.random() + ar) / n
        return np.searchsorted(np.cumsum(w), positions, side="right").astype(np.intc)
