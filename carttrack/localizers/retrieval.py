"""1-NN image retrieval over a labelled reference set, returning the top-K matches.

Similarity is the cosine similarity of L2-normalised global descriptors. The
paper's sequential baseline, :func:`temporal_constraint`, searches only the
references within ``radius_m`` (4 m) of the previous estimate.

The reference descriptors are held exactly (:class:`RetrievalIndex`, float32) or
compactly (:class:`CompactIndex`, see :class:`IndexSpec`; default ``sq6``: faiss
6-bit scalar quantization, trained on the reference set only), optionally after a
PCA fitted on the reference set only; similarities are those of the reconstructed
references, so scores stay cosines on the same scale. A compact index can carry the
exact descriptors as :class:`ExactRows` (memory-mapped from the feature cache, not in
process memory): then the ``rescore`` best candidates of every search (and of every
4 m window of :func:`temporal_constraint`) are re-scored with the exact cosines, so the
ranking is the exact index's wherever the exact winner is among them.
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data import Video
from ..features import FeatureStore
from ..measurement import Measurements
from ..threads import one_blas_thread

log = logging.getLogger(__name__)


@dataclass
class RetrievalIndex:
    """Reference descriptors (M, D) with their poses and names."""

    features: np.ndarray
    pos_m: np.ndarray
    heading_rad: np.ndarray
    names: list[str]
    video: np.ndarray

    @classmethod
    def from_videos(cls, videos: list[Video], features: list[np.ndarray]) -> "RetrievalIndex":
        for v in videos:
            if not v.labelled:
                raise ValueError(f"reference video {v.video_id} has no labels")
        return cls(np.ascontiguousarray(np.concatenate(features).astype(np.float32)),
                   np.concatenate([v.pos_m for v in videos]),
                   np.concatenate([v.heading_rad for v in videos]),
                   [n for v in videos for n in v.names],
                   np.concatenate([np.full(len(v), v.video_id) for v in videos]))

    def __len__(self) -> int:
        return len(self.names)

    @property
    def nbytes(self) -> int:
        return int(self.features.nbytes + self.pos_m.nbytes + self.heading_rad.nbytes)

    def similarity(self, query: np.ndarray) -> np.ndarray:
        return np.asarray(query, np.float32) @ self.features.T

    @property
    def rescore_n(self) -> int:
        """How many of the best candidates :meth:`rescore` re-scores (0: none, exact scores)."""
        return 0

    def rescore(self, query: np.ndarray, cand: np.ndarray, sim: np.ndarray) -> np.ndarray:
        """Exact similarities of candidates ``cand`` (N, m) of queries (N, D) whose
        index similarities are ``sim``; this index's scores are exact already."""
        return sim

    def top_k(self, query: np.ndarray, k: int, chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
        """Indices (N, k) and similarities (N, k) of the k most similar references, best
        first (the best ``rescore_n`` re-scored exactly first, when the index can).

        Chunks of ``chunk`` queries run side by side on :data:`TOP_K_THREADS` threads
        (BLAS, faiss and numpy's partition release the GIL), each product on one BLAS
        thread: a chunk's result is then the same whatever the machine's thread settings
        (OpenBLAS's threaded ``sgemm`` rounds differently from its one-thread kernel on some
        CPUs, so near-ties at the candidate cut could swap with the core count: a Ray
        worker on one thread and a process on two gave other trajectories). Chunks of 512:
        two in flight hold what one chunk of 1,024 held (each (512, M) similarity, its
        negation and its partition indices); the same candidates and scores as chunks of
        1,024 on the 10,259 EgoCart frames with the default index (its scores are the exact
        re-scores). The exact index's scores may move in the last bit with the chunk size
        (the one-thread sgemm too blocks by rows), so the chunk is fixed, not the cores' choice."""
        import os
        from concurrent.futures import ThreadPoolExecutor
        k = min(k, len(self))
        kk = min(max(k, self.rescore_n), len(self))
        idx = np.empty((len(query), k), np.int64)
        sim = np.empty((len(query), k), np.float32)
        starts = list(range(0, len(query), chunk))
        n_threads = max(1, min(TOP_K_THREADS, os.cpu_count() or 1, len(starts)))

        def one(s: int) -> None:
            q = np.asarray(query[s:s + chunk], np.float32)
            S = self.similarity(q)
            part = np.argpartition(-S, kk - 1, axis=1)[:, :kk] if kk < S.shape[1] else \
                np.tile(np.arange(kk), (len(S), 1))
            ps = self.rescore(q, part, np.take_along_axis(S, part, 1))
            order = np.argsort(-ps, axis=1, kind="stable")[:, :k]
            idx[s:s + chunk] = np.take_along_axis(part, order, 1)
            sim[s:s + chunk] = np.take_along_axis(ps, order, 1)

        with one_blas_thread():
            if n_threads == 1:
                for s in starts:
                    one(s)
            else:
                with ThreadPoolExecutor(n_threads) as pool:
                    list(pool.map(one, starts))  # each chunk writes its own rows; errors re-raised here
        return idx, sim

    def measurements(self, names, t_s, idx, sim, source) -> Measurements:
        return Measurements(tuple(names), np.asarray(t_s, float), self.pos_m[idx], self.heading_rad[idx],
                            sim.astype(float), np.ones(idx.shape, bool), None, idx, source)


TOP_K_THREADS = 2  # query chunks searched side by side by RetrievalIndex.top_k (same result as one)
DEFAULT_INDEX = "sq6"  # 6-bit scalar quantization (faiss): measured in evaluation/results_speed.md
DEFAULT_RESCORE = 10  # candidates re-scored exactly when the exact rows are at hand (results_speed.md)


class ExactRows:
    """The exact float32 descriptors of an index's references, read by row: a list of
    per-video arrays (memory-mapped cache entries, or in memory) in the index's order,
    never concatenated."""

    def __init__(self, parts):
        self.parts = [np.asarray(p) if not isinstance(p, np.memmap) else p for p in parts]
        self.starts = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.starts[-1])

    @property
    def mapped(self) -> bool:
        return all(isinstance(p, np.memmap) for p in self.parts)

    @property
    def nbytes(self) -> int:
        """Bytes of the rows held in process memory (memory-mapped rows count 0)."""
        return int(sum(p.nbytes for p in self.parts if not isinstance(p, np.memmap)))

    def take(self, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` (any shape) -> float32 array of shape ``idx.shape + (D,)``."""
        idx = np.asarray(idx)
        flat = idx.ravel()
        out = np.empty((len(flat), self.parts[0].shape[1]), np.float32)
        part = np.searchsorted(self.starts, flat, side="right") - 1
        for j in np.unique(part):
            sel = part == j
            out[sel] = self.parts[j][flat[sel] - self.starts[j]]
        return out.reshape(idx.shape + (out.shape[1],))
_SPEC = re.compile(r"^(?:exact|f16|(?:pca(?P<dim>\d+)-)?(?:f16|pq(?P<m>\d+)|sq(?P<sq>[468])))$")


@dataclass(frozen=True)
class IndexSpec:
    """How the reference descriptors are stored, by name: ``exact`` (float32),
    ``f16`` (float16), ``pcaD-f16`` (PCA to D dimensions, float16), ``pqM``
    (product quantization, M bytes per frame, faiss), ``sqB`` (faiss scalar
    quantization, B = 4, 6 or 8 bits per dimension) or ``pcaD-`` before ``pqM`` / ``sqB``."""

    name: str

    def __post_init__(self):
        m = _SPEC.match(self.name)
        if not m:
            raise ValueError(f"unknown index {self.name!r}: use exact, f16, pcaD-f16, pqM, sqB or pcaD-pqM / "
                             "pcaD-sqB (e.g. pca512-f16, pq64, sq8)")
        if self.pca_dim == 0 or self.pq_m == 0:
            raise ValueError(f"index {self.name!r}: dimensions must be positive")

    @property
    def pca_dim(self) -> int | None:
        d = _SPEC.match(self.name).group("dim")
        return int(d) if d else None

    @property
    def pq_m(self) -> int | None:
        m = _SPEC.match(self.name).group("m")
        return int(m) if m else None

    @property
    def sq_bits(self) -> int | None:
        b = _SPEC.match(self.name).group("sq")
        return int(b) if b else None

    @property
    def exact(self) -> bool:
        return self.name == "exact"


def faiss_vector(v) -> np.ndarray:
    return _import_faiss().vector_to_array(v)


def _import_faiss():
    try:
        import faiss
    except ImportError:
        from ..errors import ConfigError
        raise ConfigError("a product-quantized index (pqM) needs faiss: pip install faiss-cpu") from None
    return faiss


@dataclass
class CompactIndex(RetrievalIndex):
    """Reference descriptors as compact codes (``features``: float16 (M, d) or PQ
    uint8 (M, m)), optionally after a PCA fitted on the references. A reference is
    reconstructed as ``mean + components.T @ decode(code)``; the similarity to a
    query q is ``q . mean + (components q) . decode(code)``, computed over blocks of
    references (bounded memory)."""

    spec: IndexSpec | None = None
    mean: np.ndarray | None = None        # (D,) float32, with PCA
    components: np.ndarray | None = None  # (d, D) float16, with PCA
    pq: object | None = None              # faiss.ProductQuantizer or ScalarQuantizer
    block: int = 2048
    exact_rows: ExactRows | None = None   # the exact descriptors, for re-scoring (see ``with_exact``)
    rescore_top: int = DEFAULT_RESCORE

    def with_exact(self, rows: ExactRows | None, rescore: int = DEFAULT_RESCORE) -> "CompactIndex":
        """Re-score the best ``rescore`` candidates of each search exactly from ``rows``
        (the references' float32 descriptors in the index's order)."""
        if rows is not None and len(rows) != len(self):
            raise ValueError(f"exact rows for {len(rows)} references, index has {len(self)}")
        if rescore < 0:
            raise ValueError("rescore must be >= 0")
        self.exact_rows, self.rescore_top = rows, int(rescore)
        return self

    @property
    def rescore_n(self) -> int:
        return self.rescore_top if self.exact_rows is not None else 0

    def rescore(self, query: np.ndarray, cand: np.ndarray, sim: np.ndarray) -> np.ndarray:
        if self.exact_rows is None or self.rescore_top == 0:
            return sim
        out = np.empty(cand.shape, np.float32)
        step = max(1, 4096 // max(cand.shape[1], 1))  # bounded memory: ~4096 rows at a time
        for s in range(0, len(cand), step):
            rows = self.exact_rows.take(cand[s:s + step])
            out[s:s + step] = (rows @ np.asarray(query[s:s + step], np.float32)[:, :, None])[:, :, 0]
        return out

    @classmethod
    def from_exact(cls, index: RetrievalIndex, spec: IndexSpec, seed: int = 0,
                   cache_dir: Path | None = None) -> "CompactIndex":
        """Fit ``spec`` on the references of ``index`` (and nothing else). The PCA is
        cached in ``cache_dir/models/index``, keyed by the reference descriptors' bytes."""
        X = index.features
        mean = comps = pq = None
        if spec.pca_dim is not None:
            mean, comps = fit_pca(X, spec.pca_dim, seed, cache_dir)
            X = (X - mean) @ comps.astype(np.float32).T
        X = np.ascontiguousarray(X, np.float32)
        if spec.pq_m is not None:
            faiss = _import_faiss()
            if X.shape[1] % spec.pq_m:
                raise ValueError(f"index {spec.name}: {X.shape[1]} dimensions do not split into {spec.pq_m} parts")
            nbits = 8 if len(X) >= 256 else max(1, int(np.log2(max(len(X), 2))))
            pq = faiss.ProductQuantizer(X.shape[1], spec.pq_m, nbits)
            pq.cp.seed = int(seed)
            pq.cp.max_points_per_centroid = 10 ** 6  # no subsampling
            pq.cp.min_points_per_centroid = 1  # a store has few frames: train on what there is, quietly
            pq.verbose = False
            pq.train(X)
            codes = pq.compute_codes(X)
        elif spec.sq_bits is not None:
            faiss = _import_faiss()
            qtype = {4: faiss.ScalarQuantizer.QT_4bit, 6: faiss.ScalarQuantizer.QT_6bit,
                     8: faiss.ScalarQuantizer.QT_8bit}[spec.sq_bits]
            pq = faiss.ScalarQuantizer(X.shape[1], qtype)
            pq.train(X)
            codes = pq.compute_codes(X)
        else:
            codes = X.astype(np.float16)
        out = cls(codes, index.pos_m, index.heading_rad, index.names, index.video,
                  spec=spec, mean=mean, components=comps, pq=pq)
        log.info("index %s: %d references, %.2f MiB (exact: %.2f MiB)", spec.name, len(out),
                 out.nbytes / 2 ** 20, index.nbytes / 2 ** 20)
        return out

    @property
    def nbytes(self) -> int:
        extra = sum(a.nbytes for a in (self.mean, self.components) if a is not None)
        if self.pq is not None:  # the codebooks (PQ) or per-dimension ranges (SQ), float32
            extra += int(self.pq.M * self.pq.ksub * self.pq.dsub * 4) if hasattr(self.pq, "ksub") else \
                int(np.asarray(faiss_vector(self.pq.trained)).nbytes)
        return super().nbytes + int(extra)

    def _decode(self, codes: np.ndarray) -> np.ndarray:
        if self.pq is not None:
            return self.pq.decode(np.ascontiguousarray(codes))
        return codes.astype(np.float32)

    def similarity(self, query: np.ndarray) -> np.ndarray:
        q = np.asarray(query, np.float32)
        qp = q if self.components is None else q @ self.components.astype(np.float32).T
        out = np.empty((len(q), len(self)), np.float32)
        for s in range(0, len(self), self.block):
            out[:, s:s + self.block] = qp @ self._decode(self.features[s:s + self.block]).T
        if self.mean is not None:
            out += (q @ self.mean)[:, None]
        return out


def fit_pca(X: np.ndarray, dim: int, seed: int = 0, cache_dir: Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """PCA of the rows of ``X`` (scikit-learn): mean (D,) float32 and components
    (d, D) float16, cached atomically by the content of ``X``."""
    import hashlib

    import sklearn
    from sklearn.decomposition import PCA

    from ..cache import atomic_save_npz, load_npz, stable_hash
    d = min(int(dim), X.shape[1], len(X))
    path = None
    if cache_dir is not None:
        key = stable_hash({"x": hashlib.sha256(np.ascontiguousarray(X, np.float32).tobytes()).hexdigest(),
                           "shape": list(X.shape), "dim": d, "seed": seed, "sklearn": sklearn.__version__, "v": 1})
        path = Path(cache_dir) / "models" / "index" / f"pca-{key}.npz"
        if path.is_file():
            try:
                z = load_npz(path)
                if z["components"].shape == (d, X.shape[1]):
                    return z["mean"], z["components"]
            except (OSError, ValueError, KeyError):
                log.warning("unreadable PCA cache entry %s: refitting", path)
    pca = PCA(n_components=d, svd_solver="covariance_eigh", random_state=seed).fit(X)
    mean, comps = pca.mean_.astype(np.float32), pca.components_.astype(np.float16)
    if path is not None:
        atomic_save_npz(path, mean=mean, components=comps)
    return mean, comps


def build_index(videos: list[Video], features: list[np.ndarray], index: str = DEFAULT_INDEX,
                seed: int = 0, cache_dir: Path | None = None) -> RetrievalIndex:
    """The reference index of ``videos`` stored as ``index`` (an :class:`IndexSpec` name);
    a compact index is fitted on these references only (its PCA cached in ``cache_dir``)."""
    spec = IndexSpec(index)
    exact = RetrievalIndex.from_videos(videos, features)
    return exact if spec.exact else CompactIndex.from_exact(exact, spec, seed, cache_dir)


class RetrievalSearch:
    """The search every retrieval localizer shares: subclasses set ``index``, ``k`` and
    ``source`` in ``fit`` and implement ``query_features(video)``."""

    index: RetrievalIndex | None = None
    k: int = 10
    source: str = ""

    def query_features(self, video: Video) -> np.ndarray:
        raise NotImplementedError

    def localize(self, video: Video) -> Measurements:
        """Top-K references of every frame, best first."""
        if self.index is None:
            raise RuntimeError("call fit() before localize()")
        idx, sim = self.index.top_k(self.query_features(video), self.k)
        return self.index.measurements(video.names, video.t_s, idx, sim, self.source)

    def localize_tc(self, video: Video, radius_m: float = 4.0) -> Measurements:
        """The paper's sequential baseline: search within ``radius_m`` of the last estimate."""
        if self.index is None:
            raise RuntimeError("call fit() before localize_tc()")
        return temporal_constraint(self.index, self.query_features(video), video.names, video.t_s,
                                   radius_m, self.k, self.source)


class RetrievalLocalizer(RetrievalSearch):
    """Nearest-neighbour retrieval on global features (the paper's 1-NN)."""

    def __init__(self, store: FeatureStore, k: int = 10, name: str = "cnn", index: str = DEFAULT_INDEX,
                 seed: int = 0, rescore: int = DEFAULT_RESCORE):
        """``rescore``: with a compact ``index``, how many best candidates of each search
        are re-scored with the exact descriptors, memory-mapped from the feature cache
        (0: the compact scores as they are)."""
        if k < 1:
            raise ValueError("k must be at least 1")
        if rescore < 0:
            raise ValueError("rescore must be >= 0")
        self.store = store
        self.k = int(k)
        self.name = name
        self.index_spec = IndexSpec(index)
        self.seed = int(seed)
        self.rescore = int(rescore)
        self.index: RetrievalIndex | None = None

    @property
    def source(self) -> str:
        from ..cache import stable_hash
        src = f"retrieval:{self.store.extractor.name}-{stable_hash(self.store.extractor.params)}"
        if self.index_spec.exact:
            return src
        return f"{src}/{self.index_spec.name}" + (f"+rescore{self.rescore}" if self.rescore else "")

    def fit(self, reference: list[Video]) -> "RetrievalLocalizer":
        # memory-mapped from the feature cache (checked once per process), in memory without a cache
        feats = [self.store.mapped_video_features(v) for v in reference]
        self.index = build_index(reference, feats, self.index_spec.name, self.seed, self.store.cache_dir)
        if isinstance(self.index, CompactIndex) and self.rescore:
            self.index.with_exact(ExactRows(feats), self.rescore)
        return self

    def query_features(self, video: Video) -> np.ndarray:
        return self.store.mapped_video_features(video)


def temporal_constraint(index: RetrievalIndex, query: np.ndarray, names, t_s, radius_m: float = 4.0,
                        k: int = 10, source: str = "") -> Measurements:
    """The paper's sequential trick: frame i searches only the references within
    ``radius_m`` of frame i-1's estimate (the first frame searches everything; when
    no reference lies within the radius the whole set is searched)."""
    n = len(query)
    k = min(k, len(index))
    idx = np.empty((n, k), np.int64)
    sim = np.empty((n, k), np.float32)
    valid = np.ones((n, k), bool)
    last = None
    m = max(k, index.rescore_n)

    def best(q, cand, row):
        """The best k of ``cand`` (indices, by ``row``): the best ``m`` re-scored exactly."""
        top = cand[np.argsort(-row[cand], kind="stable")[:m]]
        ex = index.rescore(q[None], top[None], row[top][None])[0]
        order = np.argsort(-ex, kind="stable")[:k]
        return top[order], ex[order]

    everything = np.arange(len(index))
    for s in range(0, n, 512):
        q = np.asarray(query[s:s + 512], np.float32)
        with one_blas_thread():  # the same products whatever the cores (see top_k)
            S = index.similarity(q)
        for j in range(len(S)):
            i = s + j
            row = S[j]
            if last is not None:
                near = np.nonzero(np.sum((index.pos_m - last) ** 2, axis=1) <= radius_m ** 2)[0]
                if len(near):
                    loc, sc = best(q[j], near, row)
                    kk = len(loc)
                    idx[i, :kk], sim[i, :kk] = loc, sc
                    if kk < k:
                        idx[i, kk:], sim[i, kk:], valid[i, kk:] = loc[0], sc[0], False
                    last = index.pos_m[idx[i, 0]]
                    continue
            idx[i], sim[i] = best(q[j], everything, row)
            last = index.pos_m[idx[i, 0]]
    return Measurements(tuple(names), np.asarray(t_s, float), index.pos_m[idx], index.heading_rad[idx],
                        sim.astype(float), valid, None, idx, source + f"/tc{radius_m:g}m")
