"""Store map prior: the walkable area learned from the reference poses.

An occupancy grid of the cells that reference poses visited, dilated by
``dilate_m`` (carts pass a little beside where others went), smoothed with a
Gaussian of std ``smooth_m``, and stored as a log-probability ratio against the
walkable area with a floor: ``log(floor + (1 - floor) * occupancy)``, 0 on the map
and ``log(floor)`` off it (and outside the grid). A pose off the map is unlikely,
not forbidden.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..config import MapConfig


@dataclass
class MapPrior:
    origin_m: np.ndarray    # (2,) lower-left corner of cell (0, 0)
    cell_m: float
    logp: np.ndarray        # (nx, ny) log-probability ratio, <= 0
    log_floor: float
    area_m2: float          # walkable area (cells with occupancy >= 0.5)
    bounds_m: np.ndarray    # (2, 2): [[xmin, ymin], [xmax, ymax]] of the walkable cells
    is_flat: bool = False   # no map: log_prob is 0 everywhere, sample() draws within bounds_m

    @classmethod
    def from_poses(cls, pos_m: np.ndarray, cfg: MapConfig | None = None) -> "MapPrior":
        cfg = cfg or MapConfig()
        pos = np.asarray(pos_m, float).reshape(-1, 2)
        if len(pos) == 0:
            return cls.flat()
        c = cfg.cell_m
        pad = cfg.margin_m + cfg.dilate_m + 3 * cfg.smooth_m
        lo = pos.min(0) - pad
        hi = pos.max(0) + pad
        shape = tuple(np.ceil((hi - lo) / c).astype(int) + 1)
        ij = np.floor((pos - lo) / c).astype(int)
        occ = np.zeros(shape, bool)
        occ[ij[:, 0], ij[:, 1]] = True
        r = int(round(cfg.dilate_m / c))
        if r > 0:
            yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
            occ = ndimage.binary_dilation(occ, structure=(xx ** 2 + yy ** 2) <= r * r + 0.25)
        o = occ.astype(float)
        if cfg.smooth_m > 0:
            o = ndimage.gaussian_filter(o, cfg.smooth_m / c, mode="constant")
            o = np.clip(o / max(o.max(), 1e-12), 0.0, 1.0)
        f = cfg.floor
        logp = np.log(f + (1.0 - f) * o)
        walk = o >= 0.5
        area = float(walk.sum() * c * c)
        cells = np.argwhere(walk)
        bounds = np.stack([lo + cells.min(0) * c, lo + (cells.max(0) + 1) * c]) if len(cells) else np.stack([lo, hi])
        return cls(lo, c, logp, float(np.log(f)), max(area, c * c), bounds)

    @classmethod
    def flat(cls, bounds_m: np.ndarray | None = None) -> "MapPrior":
        """No map: every pose equally likely (used when there are no reference poses);
        ``bounds_m`` ([[xmin, ymin], [xmax, ymax]]) sets the area of the outlier floor
        and where :meth:`sample` draws."""
        b = np.array([[-50.0, -50.0], [50.0, 50.0]]) if bounds_m is None else np.asarray(bounds_m, float)
        b = np.stack([b[0], np.maximum(b[1], b[0] + 1.0)])
        area = float(np.prod(b[1] - b[0]))
        return cls(np.array([-1e9, -1e9]), 2e9, np.zeros((1, 1)), 0.0, area, b, True)

    def log_prob(self, xy: np.ndarray) -> np.ndarray:
        """Log-probability ratio of positions (..., 2): 0 on the map, log(floor) off it
        (outside the grid, and for non-finite positions)."""
        xy = np.asarray(xy, float)
        pad = self._padded()
        nx, ny = self.logp.shape
        if xy.ndim == 2 and xy.shape[1] == 2:
            # positions (P, 2): both coordinates as the rows of one (2, P) array (a (P, 2) array
            # broadcast against a (2,) one runs numpy's inner loop P times over 2 elements)
            c = xy.T.copy()
            c -= self.origin_m[:, None]
            c /= self.cell_m
            np.floor(c, out=c)
            # outside the grid (and NaN: fmax/fmin drop it) -> the border cell of the padded grid, log(floor)
            np.fmax(c, -1.0, out=c)
            np.fmin(c, self._grid_max(), out=c)
            c += 1.0
            flat = c[0] * (ny + 2.0)  # the padded grid's flat index: small integers, exact in float
            flat += c[1]
            return pad.ravel().take(flat.astype(np.intp))
        flat = None
        for d, n_cells in ((0, nx), (1, ny)):  # any other shape (..., 2), the same steps per coordinate
            c = np.array(xy[..., d])  # a copy (also of a single position's 0-d coordinate)
            c -= self.origin_m[d]
            c /= self.cell_m
            np.floor(c, out=c)
            np.fmax(c, -1.0, out=c)
            np.fmin(c, float(n_cells), out=c)
            c += 1.0
            if flat is None:
                flat = c * (ny + 2.0)
            else:
                flat += c
        return pad.ravel().take(flat.astype(np.intp))

    def _grid_max(self) -> np.ndarray:
        """(2, 1) the grid's cell counts (nx, ny) as floats (cached)."""
        g = self.__dict__.get("_gmax")
        if g is None or g[0, 0] != self.logp.shape[0] or g[1, 0] != self.logp.shape[1]:
            g = self.__dict__["_gmax"] = np.array([[float(self.logp.shape[0])], [float(self.logp.shape[1])]])
        return g

    def _padded(self) -> np.ndarray:
        """logp with a one-cell border of log_floor (cached)."""
        pad = self.__dict__.get("_pad")
        if pad is None or pad.shape != (self.logp.shape[0] + 2, self.logp.shape[1] + 2):
            pad = np.full((self.logp.shape[0] + 2, self.logp.shape[1] + 2), self.log_floor)
            pad[1:-1, 1:-1] = self.logp
            self.__dict__["_pad"] = pad
        return pad

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Positions (n, 2) drawn uniformly over the walkable cells."""
        walk = np.argwhere(self.logp >= np.log(0.5)) if not self.is_flat else np.zeros((0, 2), int)
        if len(walk) == 0:
            lo, hi = self.bounds_m
            return lo + rng.random((n, 2)) * (hi - lo)
        pick = walk[rng.integers(0, len(walk), n)]
        return self.origin_m + (pick + rng.random((n, 2))) * self.cell_m
