"""1-NN FISHER: retrieval on improved Fisher vectors of dense SIFT.

Pipeline (per image, grey level, 256x144):

1. **dense SIFT** (OpenCV ``SIFT.compute`` on a fixed grid of keypoints): one
   descriptor every ``step`` pixels (default 6) with keypoint size ``size`` (default
   4, i.e. OpenCV's 4x4 spatial bins of 1.5 * size = 6 px: a 24-px patch), upright
   (angle 0); grid points keep half a patch from the border. 819 descriptors per
   image with the defaults. Descriptors are cached (uint8) per video by
   :class:`carttrack.features.FeatureStore`.
2. **RootSIFT** (L1 normalise, square root), **PCA to 80 dims** (fitted per fold).
3. **spatial enhancement**: the keypoint's normalised image position
   ``(x / W - 0.5, y / H - 0.5)`` is appended to the 80 PCA dims (82-D).
4. **256-component diagonal GMM** (``sklearn.mixture.GaussianMixture``,
   ``covariance_type="diag"``) on the 82-D descriptors.
5. **improved Fisher vector**: gradients with respect to the means and the standard
   deviations, normalised by the Fisher information (Sanchez et al. 2013)::

       G_mu_k    = 1 / (N sqrt(w_k))   sum_t g_tk (x_t - mu_k) / sigma_k
       G_sigma_k = 1 / (N sqrt(2 w_k)) sum_t g_tk [((x_t - mu_k) / sigma_k)^2 - 1]

   then power normalisation ``sign(z) |z|^0.5`` and L2 normalisation:
   2 * 82 * 256 = 41,984 dims.

PCA and GMM are fitted on a subsample of the fold's **reference** descriptors only:
``fit_frames`` reference frames at an even stride, ``fit_desc_per_frame`` random
descriptors from each (seeded). The reference index stores the Fisher vectors as
float16 (41,984 x 2 bytes = 82 KiB per frame); similarities are computed in float32
blocks. Fitted PCA + GMM are cached under ``CACHE/models``.
"""
from __future__ import annotations

import logging
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..cache import stable_hash
from ..data import Video
from ..errors import DataError
from ..features import IMAGE_SIZE_WH, FeatureStore
from .training import ModelCache
from .retrieval import RetrievalIndex, RetrievalSearch

log = logging.getLogger(__name__)


def dense_grid(size_wh=IMAGE_SIZE_WH, step: int = 6, size: float = 4.0) -> np.ndarray:
    """(M, 2) keypoint centres (x, y) in pixels: every ``step`` px, half a SIFT
    patch (2 * 1.5 * size px) away from the border."""
    w, h = size_wh
    half = int(np.ceil(3.0 * size))
    xs = np.arange(half, w - half + 1, step, dtype=float)
    ys = np.arange(half, h - half + 1, step, dtype=float)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


class DenseSift:
    """Dense upright SIFT (OpenCV) on a fixed grid; FeatureExtractor protocol: extract()
    returns (N, M * 128) uint8, one row per image."""

    name = "dsift"

    def __init__(self, step: int = 6, size: float = 4.0, size_wh=IMAGE_SIZE_WH):
        self.step = int(step)
        self.size = float(size)
        self.size_wh = tuple(size_wh)
        self.grid = dense_grid(self.size_wh, self.step, self.size)
        self._sift = None

    @property
    def params(self) -> dict:
        return {"step": self.step, "size": self.size, "size_wh": list(self.size_wh), "upright": True,
                "opencv": cv2.__version__.split(".")[0], "v": 1}

    @property
    def n_desc(self) -> int:
        return len(self.grid)

    def positions(self) -> np.ndarray:
        """(M, 2) normalised keypoint positions in [-0.5, 0.5]."""
        w, h = self.size_wh
        return (self.grid / np.array([w, h], float) - 0.5).astype(np.float32)

    def describe(self, gray: np.ndarray) -> np.ndarray:
        if self._sift is None:
            self._sift = cv2.SIFT_create()
        kps = [cv2.KeyPoint(float(x), float(y), self.size, 0.0) for x, y in self.grid]
        out, des = self._sift.compute(gray, kps)
        if des is None or len(out) != len(kps):
            raise ValueError("OpenCV dropped dense keypoints; image smaller than expected?")
        return np.clip(np.round(des), 0, 255).astype(np.uint8)

    def extract(self, image_paths, names=None, progress=False) -> np.ndarray:
        from tqdm.auto import tqdm
        names = list(names) if names is not None else [Path(p).name for p in image_paths]
        out = np.empty((len(image_paths), self.n_desc * 128), np.uint8)
        for i, (p, n) in enumerate(tqdm(list(zip(image_paths, names)), desc="dense SIFT", unit="img",
                                        disable=not progress, leave=False)):
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise DataError(p, "image is missing or does not decode", frame=n)
            if (img.shape[1], img.shape[0]) != self.size_wh:
                img = cv2.resize(img, self.size_wh, interpolation=cv2.INTER_AREA)
            out[i] = self.describe(img).ravel()
        return out


def root_sift(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, np.float32)
    return np.sqrt(d / np.maximum(d.sum(axis=-1, keepdims=True), 1e-12))


def fisher_vectors(X: np.ndarray, weights: np.ndarray, means: np.ndarray, variances: np.ndarray,
                   power: float | None = 0.5, l2: bool = True) -> np.ndarray:
    """Improved Fisher vectors of B sets of T descriptors ``X`` (B, T, D) under a
    diagonal GMM (K weights, (K, D) means, (K, D) variances) -> (B, 2 K D) laid out as
    [G_mu (K*D), G_sigma (K*D)]. ``power=None`` and ``l2=False`` give the raw
    normalised gradients."""
    X = np.asarray(X, np.float32)
    if X.ndim == 2:
        X = X[None]
    B, T, D = X.shape
    w = np.asarray(weights, np.float64)
    mu = np.asarray(means, np.float32)
    var = np.asarray(variances, np.float32)
    K = len(w)
    prec = 1.0 / var
    sig = np.sqrt(var)
    flat = X.reshape(B * T, D)
    sq = flat * flat
    # log w_k + log N(x | mu_k, var_k), built in place on one (B*T, K) array
    const = (np.log(w) - 0.5 * np.log(var.astype(np.float64)).sum(1) - 0.5 * D * np.log(2 * np.pi)
             - 0.5 * (mu.astype(np.float64) ** 2 * prec).sum(1)).astype(np.float32)
    ll = flat @ (mu * prec).T
    ll -= 0.5 * (sq @ prec.T)
    ll += const
    ll -= ll.max(axis=1, keepdims=True)
    np.exp(ll, out=ll)
    ll /= ll.sum(axis=1, keepdims=True)
    gt = np.ascontiguousarray(ll.reshape(B, T, K).transpose(0, 2, 1))  # (B, K, T) posteriors
    S0 = gt.sum(2)                                                      # (B, K)
    S1 = np.matmul(gt, X)                                               # (B, K, D)
    S2 = np.matmul(gt, sq.reshape(B, T, D))
    g_mu = (S1 - S0[:, :, None] * mu) / sig
    g_sig = (S2 - 2 * S1 * mu + S0[:, :, None] * mu ** 2) / var - S0[:, :, None]
    if T:
        g_mu /= (T * np.sqrt(w)).astype(np.float32)[None, :, None]
        g_sig /= (T * np.sqrt(2 * w)).astype(np.float32)[None, :, None]
    fv = np.concatenate([g_mu.reshape(B, -1), g_sig.reshape(B, -1)], 1)
    if power is not None:
        fv = np.sign(fv) * np.abs(fv) ** power
    if l2:
        fv /= np.maximum(np.linalg.norm(fv, axis=1, keepdims=True), 1e-12)
    return fv.astype(np.float32)


class Float16Index(RetrievalIndex):
    """Retrieval index whose descriptors are stored as float16; similarities are
    float32, computed over blocks of references (bounded memory)."""

    block = 1024

    def similarity(self, query: np.ndarray) -> np.ndarray:
        q = np.asarray(query, np.float32)
        out = np.empty((len(q), len(self)), np.float32)
        for s in range(0, len(self), self.block):
            out[:, s:s + self.block] = q @ self.features[s:s + self.block].astype(np.float32).T
        return out


@dataclass(frozen=True)
class FisherConfig:
    step: int = 6
    size: float = 4.0
    pca_dim: int = 80
    n_components: int = 256
    spatial: bool = True
    power: float = 0.5
    fit_frames: int = 1000
    fit_desc_per_frame: int = 60
    gmm_max_iter: int = 30
    gmm_tol: float = 1e-3
    gmm_reg: float = 1e-6
    encode_batch: int = 8


class FisherLocalizer(RetrievalSearch):
    """1-NN retrieval on spatially enhanced improved Fisher vectors of dense SIFT."""

    def __init__(self, cache_dir=None, k: int = 10, name: str = "fisher", seed: int = 0, progress: bool = False,
                 store: FeatureStore | None = None, **cfg):
        if k < 1:
            raise ValueError("k must be at least 1")
        self.cfg = FisherConfig(**cfg)
        self.store = store if store is not None else FeatureStore(DenseSift(self.cfg.step, self.cfg.size),
                                                                   cache_dir, progress)
        self.sift: DenseSift = self.store.extractor
        self.k = int(k)
        self.name = name
        self.seed = int(seed)
        self.progress = progress
        self.models = ModelCache(cache_dir if cache_dir is not None else self.store.cache_dir)
        self.model: dict | None = None
        self.index: Float16Index | None = None
        self.train_cpu_s = 0.0
        self.trained = False
        self._memo: dict[tuple, np.ndarray] = {}

    def train_params(self) -> dict:
        return {"cfg": asdict(self.cfg), "seed": self.seed, "sift": self.sift.params, "v": 1}

    @property
    def source(self) -> str:
        return f"retrieval:fisher-{stable_hash(self.train_params())}"

    @property
    def dim(self) -> int:
        return 2 * self.n_components * self.desc_dim

    @property
    def n_components(self) -> int:
        return self.cfg.n_components

    @property
    def desc_dim(self) -> int:
        return self.cfg.pca_dim + (2 if self.cfg.spatial else 0)

    @property
    def model_nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.model.values())) if self.model else 0

    # -- descriptors ---------------------------------------------------------------
    def _raw(self, video: Video) -> np.ndarray:
        """(N, M, 128) uint8 dense SIFT of a video (cached)."""
        f = self.store.video_features(video)
        return f.reshape(len(f), -1, 128)

    def project(self, raw: np.ndarray) -> np.ndarray:
        """(..., M, 128) uint8 -> (..., M, D) RootSIFT-PCA(+xy) descriptors."""
        m = self.model
        x = (root_sift(raw) - m["pca_mean"]) @ m["pca_components"].T
        if self.cfg.spatial:
            xy = np.broadcast_to(self.sift.positions(), x.shape[:-1] + (2,))
            x = np.concatenate([x, xy], -1)
        return x.astype(np.float32)

    def _fit_pca_gmm(self, reference: list[Video]) -> dict:
        from sklearn.decomposition import PCA
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.mixture import GaussianMixture
        rng = np.random.default_rng(self.seed)
        sizes = [len(v) for v in reference]
        total = sum(sizes)
        pick = np.unique(np.round(np.linspace(0, total - 1, min(self.cfg.fit_frames, total))).astype(np.int64))
        starts = np.cumsum([0] + sizes)
        rows, xy = [], []
        pos = self.sift.positions()
        for vi, v in enumerate(reference):
            sel = pick[(pick >= starts[vi]) & (pick < starts[vi + 1])] - starts[vi]
            if not len(sel):
                continue
            raw = self._raw(v)
            for i in sel:
                j = rng.choice(raw.shape[1], size=min(self.cfg.fit_desc_per_frame, raw.shape[1]), replace=False)
                rows.append(raw[i, j])
                xy.append(pos[j])
            del raw
        R = root_sift(np.concatenate(rows))
        pca = PCA(n_components=self.cfg.pca_dim, svd_solver="full", random_state=self.seed).fit(R)
        Z = pca.transform(R).astype(np.float32)
        if self.cfg.spatial:
            Z = np.concatenate([Z, np.concatenate(xy)], 1)
        log.info("fisher: GMM %d components on %s descriptors", self.cfg.n_components, Z.shape)
        gmm = GaussianMixture(self.cfg.n_components, covariance_type="diag", max_iter=self.cfg.gmm_max_iter,
                              tol=self.cfg.gmm_tol, reg_covar=self.cfg.gmm_reg, init_params="k-means++",
                              random_state=self.seed)
        with warnings.catch_warnings():  # the EM iteration cap is deliberate (CPU budget)
            warnings.simplefilter("ignore", ConvergenceWarning)
            gmm.fit(Z)
        log.info("fisher: GMM converged=%s after %d iterations", gmm.converged_, gmm.n_iter_)
        return {"pca_mean": pca.mean_.astype(np.float32), "pca_components": pca.components_.astype(np.float32),
                "gmm_weights": gmm.weights_.astype(np.float64), "gmm_means": gmm.means_.astype(np.float32),
                "gmm_vars": gmm.covariances_.astype(np.float32), "n_fit_desc": np.array(len(Z))}

    def encode_raw(self, raw: np.ndarray) -> np.ndarray:
        """(N, M, 128) uint8 -> (N, dim) float16 Fisher vectors."""
        m = self.model
        out = np.empty((len(raw), self.dim), np.float16)
        bs = self.cfg.encode_batch
        for s in range(0, len(raw), bs):
            out[s:s + bs] = fisher_vectors(self.project(raw[s:s + bs]), m["gmm_weights"], m["gmm_means"],
                                           m["gmm_vars"], self.cfg.power).astype(np.float16)
        return out

    def encode(self, video: Video) -> np.ndarray:
        """Fisher vectors of a video (memoised for the current model)."""
        key = (tuple(video.names), str(video.image_paths[0]) if len(video) else "", id(self.model))
        fv = self._memo.get(key)
        if fv is None:
            fv = self.encode_raw(self._raw(video))
            self._memo = {k: v for k, v in self._memo.items() if k[2] == id(self.model)}
            self._memo[key] = fv
        return fv

    def clear_query_cache(self) -> None:
        """Forget memoised query Fisher vectors (so a timing includes the encoding)."""
        self._memo = {}

    # -- localizer API ---------------------------------------------------------------
    def fit(self, reference: list[Video]) -> "FisherLocalizer":
        for v in reference:
            if not v.labelled:
                raise ValueError(f"reference video {v.video_id} has no labels")
        path = self.models.path("fisher", self.train_params(), self.models.reference_key(reference), "npz")
        z = self.models.load_npz(path)
        self.trained = z is None
        if z is None:
            t0 = time.process_time()
            z = self._fit_pca_gmm(reference)
            z["train_cpu_s"] = np.array(time.process_time() - t0)
            self.models.save_npz(path, **z)
        self.train_cpu_s = float(z["train_cpu_s"])
        self.model = {k: v for k, v in z.items() if k not in ("train_cpu_s", "n_fit_desc")}
        self.n_fit_desc = int(z["n_fit_desc"])
        self._memo = {}
        feats = [self.encode(v) for v in reference]
        self.index = Float16Index(np.concatenate(feats), np.concatenate([v.pos_m for v in reference]),
                                  np.concatenate([v.heading_rad for v in reference]),
                                  [n for v in reference for n in v.names],
                                  np.concatenate([np.full(len(v), v.video_id) for v in reference]))
        self._memo = {}  # the index holds the reference vectors now
        return self

    def query_features(self, video: Video) -> np.ndarray:
        return self.encode(video)
