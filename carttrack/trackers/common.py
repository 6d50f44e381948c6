"""Pieces shared by the trackers: building the store's map and measurement model,
time steps, covariance repair and candidate bounds."""
from __future__ import annotations

import logging

import numpy as np

from ..config import MapConfig, MeasurementConfig
from ..measurement import Measurements
from .calibration import fit_measurement_model
from .map_prior import MapPrior
from .measurement_models import MeasurementModel

log = logging.getLogger(__name__)


def build_map(context, cfg: MapConfig | None) -> MapPrior:
    """The store map from the context's reference poses (flat when disabled or empty)."""
    if cfg is None or not cfg.enabled or context is None or context.ref_pos_m is None or len(context.ref_pos_m) == 0:
        return MapPrior.flat()
    return MapPrior.from_poses(context.ref_pos_m, cfg)


def build_model(context, cfg: MeasurementConfig, map_prior: MapPrior) -> MeasurementModel:
    pairs = list(context.calibration) if context is not None else []
    area = map_prior.area_m2
    if map_prior.is_flat and context is not None and context.ref_pos_m is not None and len(context.ref_pos_m):
        area = MapPrior.from_poses(context.ref_pos_m).area_m2  # floor density from the store even without the prior
    return fit_measurement_model(pairs, cfg, area, getattr(context, "cache_dir", None))


def measurement_bounds(meas: Measurements, margin_m: float = 5.0) -> np.ndarray:
    p = meas.pos_m[meas.valid]
    return np.stack([p.min(0) - margin_m, p.max(0) + margin_m])


def frame_dt(t_s: np.ndarray) -> np.ndarray:
    """Elapsed time before each frame (0 for the first), never negative."""
    dt = np.zeros(len(t_s))
    if len(t_s) > 1:
        dt[1:] = np.maximum(np.diff(np.asarray(t_s, float)), 0.0)
    return dt


def ensure_psd(cov: np.ndarray, eps: float = 1e-9, rel: float = 0.0) -> np.ndarray:
    """Symmetrise (..., n, n) covariances and lift their eigenvalues to at least
    ``max(eps, rel * largest eigenvalue)`` (negative and tiny ones alike), leaving
    larger eigenvalues and the eigenvectors as they are. A matrix with a non-finite
    entry is returned symmetrised but otherwise unchanged."""
    c = 0.5 * (np.asarray(cov, float) + np.swapaxes(cov, -1, -2))
    flat = c.reshape(-1, c.shape[-2], c.shape[-1])
    ok = np.isfinite(flat).all(axis=(1, 2))
    out = flat.copy()
    if ok.any():
        w, v = np.linalg.eigh(flat[ok])
        floor = np.maximum(eps, rel * w.max(axis=-1, keepdims=True))
        if (w < floor).any():
            lifted = np.einsum("nij,nj,nkj->nik", v, np.maximum(w, floor), v)
            need = (w < floor).any(axis=-1)
            sub = out[ok]
            sub[need] = 0.5 * (lifted[need] + np.swapaxes(lifted[need], -1, -2))
            out[ok] = sub
    return out.reshape(c.shape)
