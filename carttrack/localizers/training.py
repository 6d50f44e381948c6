"""Training utilities of the trained localizers: model cache, seeding, regression outputs.

Trained artifacts live under ``CACHE/models/<kind>-<params hash>/<reference key>.<ext>``:
``params`` is every training parameter (and the parameters of the input features),
the reference key hashes every reference image's name and bytes (per video, like
:class:`carttrack.features.FeatureStore`) plus the videos' labels. Writes are
atomic (:mod:`carttrack.cache`), so a crash never leaves a half-written model and
two processes that train the same model just both write the same file.
"""
from __future__ import annotations

import io
import logging
import os
import random
from pathlib import Path
from typing import Callable

import numpy as np

from ..angles import angle_diff_rad, heading_from_uv
from ..cache import atomic_save_npz, atomic_write_bytes, hash_files, load_npz, stable_hash
from ..data import Video
from ..measurement import Measurements

log = logging.getLogger(__name__)

class VideoKeys:
    """Cache keys of videos and reference sets. The hash of a video's images is
    remembered by this object (on the paths, sizes and mtimes of its images), so one
    owner (a :class:`ModelCache`, a fold localizer) re-reads every image once."""

    def __init__(self):
        self._image_hashes: dict[tuple, str] = {}

    def video_key(self, video: Video) -> str:
        """Hash of one video's images (names and bytes) and labels."""
        stamp = []
        for p in video.image_paths:
            try:
                st = os.stat(p)
                stamp.append((str(p), st.st_size, st.st_mtime_ns))
            except OSError:
                stamp.append((str(p), -1, -1))
        memo = (tuple(video.names), tuple(stamp))
        h = self._image_hashes.get(memo)
        if h is None:
            h = hash_files(video.image_paths, video.names)
            self._image_hashes[memo] = h
        labels = None
        if video.labelled:
            labels = stable_hash([np.round(video.pos_m, 6).tolist(), np.round(video.heading_rad, 6).tolist()])
        return stable_hash({"video": int(video.video_id), "images": h, "labels": labels})

    def reference_key(self, videos: list[Video]) -> str:
        """Key of a reference set: order-sensitive (it fixes the training order)."""
        return stable_hash([self.video_key(v) for v in videos])


class ModelCache:
    """Trained models on disk. ``cache_dir=None`` disables caching (always train)."""

    def __init__(self, cache_dir: Path | None):
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.keys = VideoKeys()

    def reference_key(self, videos: list[Video]) -> str:
        return self.keys.reference_key(videos)

    def path(self, kind: str, params: dict, ref_key: str, ext: str) -> Path | None:
        if self.cache_dir is None:
            return None
        return self.cache_dir / "models" / f"{kind}-{stable_hash(params)}" / f"{ref_key}.{ext}"

    def load_npz(self, path: Path | None) -> dict | None:
        if path is None or not path.is_file():
            return None
        try:
            return load_npz(path)
        except (OSError, ValueError, KeyError, EOFError):
            log.warning("unreadable cache entry %s: retraining", path)
            return None

    def save_npz(self, path: Path | None, **arrays) -> None:
        if path is not None:
            atomic_save_npz(path, **arrays)

    def load_torch(self, path: Path | None):
        if path is None or not path.is_file():
            return None
        import torch
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # noqa: BLE001 - any unreadable entry just retrains
            log.warning("unreadable cache entry %s: retraining", path)
            return None

    def save_torch(self, path: Path | None, obj) -> None:
        if path is None:
            return
        import torch
        buf = io.BytesIO()
        torch.save(obj, buf)
        atomic_write_bytes(path, buf.getvalue())

    def cached(self, kind: str, params: dict, ref_key: str, train: Callable[[], dict]) -> dict:
        """npz-backed memo: ``train()`` returns a dict of arrays, stored once."""
        p = self.path(kind, params, ref_key, "npz")
        z = self.load_npz(p)
        if z is not None:
            log.info("%s from cache %s", kind, p)
            return z
        out = train()
        self.save_npz(p, **out)
        return out


def seed_everything(seed: int) -> np.random.Generator:
    """Seed torch, numpy and random; returns a numpy Generator for the caller."""
    import torch
    torch.manual_seed(seed)
    np.random.seed(seed % (2 ** 32))
    random.seed(seed)
    return np.random.default_rng(seed)


def labels_xyuv(videos: list[Video]) -> np.ndarray:
    """(N, 4) targets x, y, u, v of labelled videos."""
    pos = np.concatenate([v.pos_m for v in videos])
    h = np.concatenate([v.heading_rad for v in videos])
    return np.column_stack([pos, np.cos(h), np.sin(h)]).astype(np.float64)


def xyuv_to_pose(pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) x, y, u, v -> positions (N, 2) and headings (N,): (u, v) is renormalised
    (only its direction matters)."""
    pred = np.asarray(pred, float)
    return pred[:, :2].copy(), heading_from_uv(pred[:, 2], pred[:, 3])


def residuals(pred_pos: np.ndarray, pred_head: np.ndarray, video: Video) -> np.ndarray:
    """(N, 3) residuals (dx, dy, dheading) of predictions against a labelled video."""
    return np.column_stack([pred_pos - video.pos_m, angle_diff_rad(pred_head, video.heading_rad)])


COV_METHODS = ("mcd", "full", "decorrelated")
DEFAULT_COV_METHOD = "mcd"


def integrated_autocorr_frames(res: np.ndarray, max_lag: int | None = None) -> float:
    """Integrated autocorrelation time (in frames) of a residual sequence (N, d):
    ``1 + 2 * sum_k rho_k`` of each standardised component, summed over lags until the
    autocorrelation first drops below zero (the initial positive sequence), averaged over
    components. 1 for independent residuals; n frames with correlated errors carry the
    information of about n / tau independent ones."""
    res = np.asarray(res, float)
    n = len(res)
    if n < 4:
        return 1.0
    max_lag = min(n - 1, max_lag if max_lag is not None else max(1, n // 4))
    taus = []
    for c in res.T:
        c = c - c.mean()
        var = float(c @ c)
        if var <= 1e-18:
            continue
        f = np.fft.rfft(c, 2 * n)
        ac = np.fft.irfft(f * np.conj(f))[:max_lag + 1] / var
        neg = np.nonzero(ac[1:] < 0)[0]
        stop = int(neg[0]) + 1 if len(neg) else max_lag + 1
        taus.append(1.0 + 2.0 * float(ac[1:stop].sum()))
    return float(max(1.0, np.mean(taus))) if taus else 1.0


def calibrate_cov(res: np.ndarray, support_fraction: float = 0.9, seed: int = 0, method: str = "mcd") -> np.ndarray:
    """(3, 3) covariance of validation residuals (dx_m, dy_m, dheading_rad), in frame order.

    ``mcd``: minimum covariance determinant on ``support_fraction`` of the residuals:
    the core of the error distribution, leaving the gross errors (wrong aisle) to the
    tracker's heavy-tailed model. ``full``: the sample covariance of every residual (the
    regressors' errors are a broad distribution, not a core plus rare outliers).
    ``decorrelated``: ``full`` times the residuals' integrated autocorrelation time
    (:func:`integrated_autocorr_frames`): a regressor errs the same way for many
    consecutive frames, so a tracker that multiplies per-frame likelihoods as if they
    were independent would otherwise count one error many times over.
    Fewer than 10 residuals: the sample covariance; a small floor keeps it positive definite.
    """
    if method not in COV_METHODS:
        raise ValueError(f"unknown covariance calibration {method!r}; choose from {', '.join(COV_METHODS)}")
    res = np.asarray(res, float)
    if len(res) >= 10 and method == "mcd":
        from sklearn.covariance import MinCovDet
        try:
            cov = MinCovDet(support_fraction=support_fraction, random_state=seed).fit(res).covariance_
        except ValueError:
            cov = np.cov(res.T)
    elif len(res) >= 2:
        cov = np.cov(res.T)
    else:
        cov = np.diag([1.0, 1.0, 0.1])
    if method == "decorrelated":
        cov = cov * integrated_autocorr_frames(res)
    cov = 0.5 * (cov + cov.T) + np.diag([1e-4, 1e-4, 1e-5])
    return cov


def regression_measurements(video: Video, pred_xyuv: np.ndarray, cov: np.ndarray, source: str) -> Measurements:
    """Measurements with K=1: ``cov`` (3, 3), one calibrated covariance for every frame,
    or (N, 3, 3), one per frame (:mod:`carttrack.localizers.disagreement`)."""
    pos, head = xyuv_to_pose(pred_xyuv)
    n = len(video)
    cov = np.asarray(cov, float)
    cov = cov[:, None] if cov.shape == (n, 3, 3) else np.broadcast_to(cov, (n, 1, 3, 3)).copy()
    return Measurements(tuple(video.names), np.asarray(video.t_s, float), pos[:, None, :], head[:, None],
                        np.ones((n, 1)), np.ones((n, 1), bool), cov, None, source)


def validation_measurements(val_video: Video, val_res: np.ndarray, cov: np.ndarray, source: str) -> Measurements:
    """The validation model's measurements of the validation video (K = 1): its
    predictions are the labels plus the stored residuals ``val_res`` (N, 3); ``cov``
    (3, 3) or (N, 3, 3) as in :func:`regression_measurements`. What a tracker's output
    covariance is calibrated on for a regressor (:func:`carttrack.uncertainty.fit_validation_calibration`)."""
    res = np.asarray(val_res, float)
    pos = np.asarray(val_video.pos_m, float) + res[:, :2]
    head = np.asarray(val_video.heading_rad, float) + res[:, 2]  # (u, v) below: wrapped by xyuv_to_pose
    return regression_measurements(val_video, np.column_stack([pos, np.cos(head), np.sin(head)]), cov,
                                   f"{source}/validation-{val_video.video_id}")


def state_dict_nbytes(state: dict) -> int:
    return int(sum(v.numel() * v.element_size() for v in state.values() if hasattr(v, "numel")))


def pick_validation(reference: list[Video], val_video: int | None = None) -> tuple[list[Video], Video]:
    """Split the reference set into (training videos, validation video). The default
    validation video is the last reference video (highest id, ``reference`` order)."""
    if len(reference) < 2:
        raise ValueError("a validation split needs at least two reference videos")
    if val_video is None:
        val = reference[-1]
    else:
        m = [v for v in reference if v.video_id == val_video]
        if not m:
            raise ValueError(f"validation video {val_video} is not a reference video")
        val = m[0]
    return [v for v in reference if v is not val], val


# --- optional backbone fine-tuning: EfficientNet-Lite0's last stage on cached inputs ---

class EffnetStageInput:
    """Feature extractor (FeatureExtractor protocol) giving the *input* of
    EfficientNet-Lite0's last stage (block 15): (192, h, w) maps, 4x8 for 256x144
    images, flattened and stored as float16. Fine-tuning that stage then needs no
    pass through the frozen part of the network."""

    name = "effnet-lite0-stage-in"

    def __init__(self, base=None, batch_size: int = 32):
        from ..features import EfficientNetLite0
        self.base = base if base is not None else EfficientNetLite0(batch_size=batch_size)
        self.shape: tuple[int, int, int] | None = None

    @property
    def params(self) -> dict:
        return {**self.base.params, "pool": None, "l2": False, "layer": "blocks[15].input",
                "dtype": "float16", "v": 1}

    def stage_input(self, batch_rgb: np.ndarray):
        import torch
        m = self.base.model()
        x = torch.from_numpy(batch_rgb).permute(0, 3, 1, 2).float().div_(255.0)
        mean = torch.tensor(self.base.MEAN).view(1, 3, 1, 1)
        std = torch.tensor(self.base.STD).view(1, 3, 1, 1)
        with torch.inference_mode():
            x = m._swish(m._bn0(m._conv_stem((x - mean) / std)))
            for block in m._blocks[:-1]:
                x = block(x)
        return x

    def extract(self, image_paths, names=None, progress=False) -> np.ndarray:
        from tqdm.auto import tqdm

        from ..features import read_image_rgb
        names = list(names) if names is not None else [Path(p).name for p in image_paths]
        out = None
        bs = self.base.batch_size
        with tqdm(total=len(image_paths), desc=f"features {self.name}", unit="img",
                  disable=not progress, leave=False) as bar:
            for s in range(0, len(image_paths), bs):
                batch = np.stack([read_image_rgb(p, n, self.base.size_wh)
                                  for p, n in zip(image_paths[s:s + bs], names[s:s + bs])])
                f = self.stage_input(batch)
                self.shape = tuple(f.shape[1:])
                if out is None:
                    out = np.empty((len(image_paths), int(np.prod(self.shape))), np.float16)
                out[s:s + bs] = f.reshape(len(batch), -1).numpy().astype(np.float16)
                bar.update(len(batch))
        return out if out is not None else np.empty((0, 0), np.float16)


def last_stage_module(base=None):
    """A trainable copy of EfficientNet-Lite0's last stage + head conv, mapping the
    (B, 192, h, w) stage input to the L2-normalised global 1280-D descriptor (exactly
    the frozen descriptor before any training). BatchNorm statistics stay frozen."""
    import copy

    import torch
    from torch import nn

    from ..features import EfficientNetLite0
    base = base if base is not None else EfficientNetLite0()
    m = base.model()

    class LastStage(nn.Module):
        def __init__(self):
            super().__init__()
            self.block = copy.deepcopy(m._blocks[-1])
            self.conv_head = copy.deepcopy(m._conv_head)
            self.bn1 = copy.deepcopy(m._bn1)
            self.act = copy.deepcopy(m._swish)
            for p in self.parameters():
                p.requires_grad_(True)

        def train(self, mode: bool = True):
            super().train(mode)
            for mod in self.modules():  # frozen BN statistics, no drop-connect
                if isinstance(mod, nn.BatchNorm2d):
                    mod.eval()
            self.block.training = False
            return self

        def forward(self, x):
            x = self.act(self.bn1(self.conv_head(self.block(x))))
            x = x.mean(dim=(2, 3))
            return torch.nn.functional.normalize(x, dim=1)

    return LastStage()
