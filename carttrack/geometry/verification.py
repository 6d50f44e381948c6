"""Geometric verification of retrieval candidates, and the pose refined from it.

For every frame and each of its first ``top_k`` candidates (a labelled reference
image), the local features of the two images (:mod:`carttrack.geometry.local_features`)
are matched (RootSIFT, Lowe ratio test) and ``cv2.findEssentialMat`` (RANSAC family,
the calibrated :class:`~carttrack.geometry.camera.PinholeCamera`) and
``cv2.recoverPose`` give the inlier count, the relative yaw and the bearing of the
query camera seen from the reference (:func:`verify_pair`). Then, per frame
(:func:`refine_frame`):

* a candidate is *verified* with at least ``min_inliers`` inliers (and
  ``min_inlier_ratio`` of its matches) and a relative yaw within ``max_yaw_deg``;
* verified candidates are re-ranked first, most inliers first; their heading becomes
  the reference heading plus the relative yaw;
* where >= 2 verified references within ``cluster_radius_m`` of the best one have a
  bearing (enough parallax), the query position is the inlier-weighted least-squares
  intersection of the lines from each reference position along its bearing, with a
  weak prior (``prior_weight`` inliers) at the best candidate; that refined pose is
  prepended as candidate 0 (``GeometricEvidence.refined``).

Degenerate cases never raise and never give NaN: too few keypoints or matches, a
failed or degenerate RANSAC, an implausible yaw: the candidate is simply not verified;
the same view (no displacement): verified with yaw 0 and no bearing; no parallax: a
yaw but no bearing. A frame where nothing verifies keeps its appearance-only
candidates.

Pair results are memoised per (query image, reference image) in memory and cached
per video on disk (content-keyed, atomic), so the references' local features and the
pairs are computed once.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..angles import circular_mean_rad, wrap_rad
from ..cache import arrays_sha256, atomic_save_npz, code_digest, load_npz, stable_hash
from ..config import VerifySection
from ..threads import one_blas_thread
from ..measurement import GeometricEvidence, Measurements
from .camera import PinholeCamera, raw_bearing_rad, raw_yaw_rad
from .local_features import LocalFeatureSet, LocalFeatureSets

log = logging.getLogger(__name__)

RANSAC_METHODS = {"usac_fast": cv2.USAC_FAST, "usac_default": cv2.USAC_DEFAULT, "usac_magsac": cv2.USAC_MAGSAC,
                  "ransac": cv2.RANSAC}
VERIFY_THREADS = 2  # frames verified side by side by Verifier._fill (same results as one thread)
ROOT_SIFT_MEMO = 128  # reference images whose RootSIFT a Verifier keeps (most recent; ~150 KB each at 300 keypoints)
# pair status codes
OK, FEW_MATCHES, RANSAC_FAILED, STATIC, NO_PARALLAX, YAW_TOO_LARGE = range(6)


@dataclass(frozen=True)
class PairGeometry:
    """The two-view geometry of a (reference, query) image pair; angles raw (camera
    frame, see :mod:`carttrack.geometry.camera`)."""

    matches: int
    inliers: int
    raw_yaw_rad: float
    raw_bearing_rad: float
    yaw_ok: bool
    bearing_ok: bool
    status: int

    @classmethod
    def failed(cls, matches: int, status: int) -> "PairGeometry":
        return cls(int(matches), 0, 0.0, 0.0, False, False, status)


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (L1-normalise, square root): unit L2 norm, float32."""
    d = desc.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-6)
    return np.sqrt(d, out=d)


def ratio_matches(sim: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Lowe's ratio test on a (n_q, n_r) cosine-similarity matrix of unit descriptors
    (distance^2 = 2 - 2 sim): indices (query, reference) of the matches kept. The
    matrix is overwritten."""
    if sim.shape[0] == 0 or sim.shape[1] < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rows = np.arange(sim.shape[0])
    best = np.argmax(sim, axis=1)
    s1 = sim[rows, best]
    sim[rows, best] = -np.inf
    s2 = np.max(sim, axis=1)
    keep = np.maximum(2.0 - 2.0 * s1, 0.0) < ratio * ratio * np.maximum(2.0 - 2.0 * s2, 0.0)
    return rows[keep], best[keep]


def _ratio_keep(sim3: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """The ratio test of (n_q, m, n_r) similarities, m reference images of n_r >= 2
    descriptors side by side: (n_q, m) kept and best reference index. The array is
    overwritten. Per (row, image) the same operations as :func:`ratio_matches` on that
    image alone (the first maximum, the maximum of the rest), with fewer calls."""
    best = np.argmax(sim3, axis=2)
    b = best[:, :, None]
    s1 = np.take_along_axis(sim3, b, axis=2)[:, :, 0]
    np.put_along_axis(sim3, b, -np.inf, axis=2)
    s2 = np.max(sim3, axis=2)
    keep = np.maximum(2.0 - 2.0 * s1, 0.0) < ratio * ratio * np.maximum(2.0 - 2.0 * s2, 0.0)
    return keep, best


def ratio_matches_blocks(sim: np.ndarray, widths: list[int], ratio: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`ratio_matches` of each column block of ``sim`` (blocks of ``widths``
    columns, in order): the same matches, with one pass over the blocks of equal width
    instead of one per block. ``sim`` may be overwritten."""
    out: list = [None] * len(widths)
    off = np.cumsum([0] + list(widths))
    rows = np.arange(sim.shape[0])
    groups: dict[int, list[int]] = {}
    for n, w in enumerate(widths):
        groups.setdefault(int(w), []).append(n)
    for w, blocks in groups.items():
        if sim.shape[0] == 0 or w < 2:
            for n in blocks:
                out[n] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            continue
        run = all(off[blocks[i + 1]] == off[blocks[i]] + w for i in range(len(blocks) - 1))
        if run:  # contiguous blocks of one width: a (n_q, m, w) view
            sim3 = sim[:, off[blocks[0]]:off[blocks[0]] + w * len(blocks)].reshape(sim.shape[0], len(blocks), w)
        else:
            sim3 = np.stack([sim[:, off[n]:off[n] + w] for n in blocks], axis=1)
        keep, best = _ratio_keep(sim3, ratio)
        for m, n in enumerate(blocks):
            out[n] = (rows[keep[:, m]], best[keep[:, m], m])
    return out


def median(a: np.ndarray) -> float:
    """``np.median`` of a 1-D array of finite values, the same value bit for bit,
    without its general machinery (it is called per pair)."""
    n = len(a)
    if n == 0 or not np.isfinite(a).all():
        return float(np.median(a))
    s = np.sort(a)
    h = n // 2
    return float(s[h]) if n % 2 else float((s[h - 1] + s[h]) / 2.0)


def bf_matches(dq: np.ndarray, dr: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """The same ratio test through ``cv2.BFMatcher.knnMatch`` (for comparison)."""
    if len(dq) == 0 or len(dr) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ms = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dq, dr, k=2)
    good = [m[0] for m in ms if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    return (np.array([g.queryIdx for g in good], np.int64), np.array([g.trainIdx for g in good], np.int64))


def two_view(pts_r: np.ndarray, pts_q: np.ndarray, camera: PinholeCamera, cfg: VerifySection) -> PairGeometry:
    """Essential matrix, inliers, yaw and bearing from matched pixel points (n, 2) of a
    reference and a query image."""
    n = len(pts_r)
    if n < cfg.min_matches:
        return PairGeometry.failed(n, FEW_MATCHES)
    pts_r = np.ascontiguousarray(pts_r, np.float64)
    pts_q = np.ascontiguousarray(pts_q, np.float64)
    flow = np.linalg.norm(pts_q - pts_r, axis=1)
    if median(flow) < cfg.static_flow_px:  # the same view: no rotation, no baseline to speak of
        still = int(np.sum(flow < max(2 * cfg.static_flow_px, cfg.ransac_threshold_px)))
        return PairGeometry(n, still, 0.0, 0.0, True, False, STATIC)
    K = camera.matrix
    try:
        E, mask = cv2.findEssentialMat(pts_r, pts_q, K, method=RANSAC_METHODS[cfg.ransac],
                                       prob=cfg.ransac_confidence, threshold=cfg.ransac_threshold_px,
                                       maxIters=cfg.ransac_max_iters)
    except cv2.error:
        return PairGeometry.failed(n, RANSAC_FAILED)
    if E is None or mask is None or E.shape[0] < 3 or not np.all(np.isfinite(E)):
        return PairGeometry.failed(n, RANSAC_FAILED)
    E = E[:3]
    inl = mask.ravel() > 0
    n_in = int(inl.sum())
    if n_in < 5:
        return PairGeometry.failed(n, RANSAC_FAILED)
    # R, t come from decomposing E; the points only pick the solution with the points in
    # front of both cameras, so a spread subset of the inliers (at most 50) picks the same
    sel = np.nonzero(inl)[0]
    sel = sel[np.linspace(0, len(sel) - 1, min(len(sel), 50)).astype(int)]
    try:
        _, R, t, _ = cv2.recoverPose(E, pts_r[sel], pts_q[sel], K)
    except cv2.error:
        return PairGeometry.failed(n, RANSAC_FAILED)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return PairGeometry.failed(n, RANSAC_FAILED)
    yaw = raw_yaw_rad(R)
    if abs(yaw) > np.radians(cfg.max_yaw_deg):
        return PairGeometry(n, n_in, 0.0, 0.0, False, False, YAW_TOO_LARGE)
    # parallax: displacement left once the rotation is undone (infinite homography K R K^-1)
    H = K @ R @ camera.inverse_matrix
    pr = np.column_stack([pts_r[inl], np.ones(n_in)]) @ H.T
    z = pr[:, 2]
    ok = np.abs(z) > 1e-9
    par = np.linalg.norm(pts_q[inl][ok] - pr[ok, :2] / z[ok, None], axis=1) if ok.any() else np.zeros(1)
    if median(par) < cfg.min_parallax_px:
        return PairGeometry(n, n_in, yaw, 0.0, True, False, NO_PARALLAX)
    bearing = raw_bearing_rad(R, t)
    if not np.isfinite(bearing):
        return PairGeometry(n, n_in, yaw, 0.0, True, False, NO_PARALLAX)
    return PairGeometry(n, n_in, yaw, bearing, True, True, OK)


def match_pair(desc_q, desc_r, cfg: VerifySection) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test matches (query indices, reference indices) of two images' uint8 SIFT."""
    dq, dr = root_sift(desc_q), root_sift(desc_r)
    if cfg.matcher == "bf":
        return bf_matches(dq, dr, cfg.ratio)
    return ratio_matches(dq @ dr.T, cfg.ratio)


def verify_pair(kp_q, desc_q, kp_r, desc_r, camera: PinholeCamera, cfg: VerifySection) -> PairGeometry:
    """Match a query and a reference image's local features (uint8 SIFT) and verify."""
    if len(kp_q) < cfg.min_matches or len(kp_r) < cfg.min_matches:
        return PairGeometry.failed(0, FEW_MATCHES)
    iq, ir = match_pair(desc_q, desc_r, cfg)
    return two_view(kp_r[ir], kp_q[iq], camera, cfg)


@dataclass(frozen=True)
class PairTable:
    """Pair results of a sequence's candidates, (N, K) arrays (K = verified columns)."""

    matches: np.ndarray
    inliers: np.ndarray
    raw_yaw_rad: np.ndarray
    raw_bearing_rad: np.ndarray
    yaw_ok: np.ndarray
    bearing_ok: np.ndarray
    status: np.ndarray

    FIELDS = ("matches", "inliers", "raw_yaw_rad", "raw_bearing_rad", "yaw_ok", "bearing_ok", "status")

    @classmethod
    def empty(cls, n: int, k: int) -> "PairTable":
        return cls(np.zeros((n, k), np.int32), np.zeros((n, k), np.int32), np.zeros((n, k)), np.zeros((n, k)),
                   np.zeros((n, k), bool), np.zeros((n, k), bool), np.full((n, k), -1, np.int8))

    def set(self, i: int, k: int, g: PairGeometry) -> None:
        for f in self.FIELDS:
            getattr(self, f)[i, k] = getattr(g, f)


def verified_mask(table: PairTable | PairGeometry, cfg: VerifySection):
    """Which pairs verify: a believable yaw, at least ``min_inliers`` inliers and at
    least ``min_inlier_ratio`` of the matches (arrays for a table, a bool for a pair)."""
    return (np.asarray(table.yaw_ok) & (np.asarray(table.inliers) >= cfg.min_inliers)
            & (np.asarray(table.inliers) >= cfg.min_inlier_ratio * np.maximum(table.matches, 1)))


@dataclass(frozen=True)
class FrameRefinement:
    order: np.ndarray          # candidate indices, new rank order
    heading_rad: np.ndarray    # (k,) corrected headings, in the original candidate order
    verified: np.ndarray       # (k,) bool, original order
    refined_pose: np.ndarray | None   # (3,) x, y, heading
    refined_cov: np.ndarray | None    # (3, 3)
    refined_inliers: int


def refine_frame(pos_m: np.ndarray, heading_rad: np.ndarray, inliers: np.ndarray, verified: np.ndarray,
                 raw_yaw: np.ndarray, raw_bearing: np.ndarray, bearing_ok: np.ndarray, camera: PinholeCamera,
                 cfg: VerifySection) -> FrameRefinement:
    """Re-rank one frame's candidates (k,), correct their headings, refine the pose."""
    head = np.array(heading_rad, float)
    head[verified] = wrap_rad(head[verified] + camera.heading_change_rad(raw_yaw[verified]))
    ver_idx = np.nonzero(verified)[0]
    ver_idx = ver_idx[np.argsort(-inliers[ver_idx], kind="stable")]
    order = np.concatenate([ver_idx, np.nonzero(~verified)[0]]).astype(np.int64)
    if len(ver_idx) == 0:
        return FrameRefinement(order, head, verified, None, None, 0)
    b = ver_idx[0]
    near = ver_idx[np.linalg.norm(pos_m[ver_idx] - pos_m[b], axis=1) <= cfg.cluster_radius_m]
    lines = near[bearing_ok[near]]
    if len(lines) < 2:
        return FrameRefinement(order, head, verified, None, None, 0)
    w = inliers[lines].astype(float)
    phi = camera.floor_bearing_rad(heading_rad[lines], raw_bearing[lines])  # from the reference heading, uncorrected
    nrm = np.column_stack([-np.sin(phi), np.cos(phi)])  # normals of the lines
    A = np.einsum("k,ki,kj->ij", w, nrm, nrm) + cfg.prior_weight * np.eye(2)
    rhs = np.einsum("k,ki,k->i", w, nrm, np.sum(nrm * pos_m[lines], axis=1)) + cfg.prior_weight * pos_m[b]
    try:
        x = np.linalg.solve(A, rhs)
    except np.linalg.LinAlgError:
        return FrameRefinement(order, head, verified, None, None, 0)
    if not np.all(np.isfinite(x)) or np.linalg.norm(x - pos_m[b]) > cfg.max_shift_m:
        return FrameRefinement(order, head, verified, None, None, 0)
    wh = inliers[near].astype(float)
    h = float(circular_mean_rad(head[near], wh))
    r = np.sum(nrm * (x - pos_m[lines]), axis=1)
    tot = float(w.sum() + cfg.prior_weight)
    s2 = (np.sum(w * r * r) + cfg.prior_weight * np.sum((x - pos_m[b]) ** 2)) / tot + 0.05 ** 2
    cov = np.zeros((3, 3))
    cov[:2, :2] = np.linalg.inv(A) * tot * s2
    dh = wrap_rad(head[near] - h)
    cov[2, 2] = float(np.sum(wh * dh * dh) / wh.sum()) + np.radians(1.0) ** 2
    return FrameRefinement(order, head, verified, np.array([x[0], x[1], h]), cov, int(inliers[near].sum()))


class Verifier:
    """Verifies the candidates of :class:`Measurements` against the reference images.

    ``refs`` are the local features of the reference images in the order of the
    localizer's index (``Measurements.ref_index`` points into it)."""

    def __init__(self, cfg: VerifySection, camera: PinholeCamera, cache_dir: Path | None = None,
                 feature_params: dict | None = None):
        self.cfg = cfg
        self.camera = camera
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.feature_params = feature_params or {}
        self._memo: dict[tuple[str, str], PairGeometry] = {}
        self.timing = defaultdict(float)  # seconds and counts: "pairs", "frames", "match_s", "geometry_s"
        # RootSIFT of the reference images seen last (consecutive frames share most candidates)
        self._root: OrderedDict[str, np.ndarray] = OrderedDict()
        self._root_lock = threading.Lock()

    def _root_sift_ref(self, name: str, desc: np.ndarray) -> np.ndarray:
        """:func:`root_sift` of reference image ``name``'s descriptors, memoised (the
        same array as computing it again)."""
        with self._root_lock:
            r = self._root.get(name)
            if r is not None:
                self._root.move_to_end(name)
                return r
        r = root_sift(desc)
        with self._root_lock:
            self._root[name] = r
            while len(self._root) > ROOT_SIFT_MEMO:
                self._root.popitem(last=False)
        return r

    def pair_params(self) -> dict:
        c = asdict(self.cfg)
        for key in ("cluster_radius_m", "prior_weight", "max_shift_m", "min_inliers", "min_inlier_ratio"):
            c.pop(key)  # these act after the pair geometry
        return {"verify": c, "focal_px": round(self.camera.focal_px, 6), "size_wh": list(self.camera.size_wh),
                "principal": [round(v, 6) for v in self.camera.principal_px], "features": self.feature_params, "v": 1}

    def pair_table(self, meas: Measurements, query: LocalFeatureSet,
                   refs: LocalFeatureSet | LocalFeatureSets) -> PairTable:
        if meas.ref_index is None:
            raise ValueError("verification needs Measurements.ref_index (retrieval candidates)")
        if len(query) != len(meas) or list(query.names) != list(meas.names):
            raise ValueError("query local features do not match the measurements' frames")
        k = min(self.cfg.top_k, meas.k)
        ref_names = np.asarray(refs.names)
        cand = ref_names[meas.ref_index[:, :k]]
        path = None
        if self.cache_dir is not None:
            key = stable_hash({"p": self.pair_params(), "q": stable_hash(list(meas.names)),
                               "c": stable_hash(np.where(meas.valid[:, :k], cand, "").tolist())})
            path = self.cache_dir / "verification" / f"{key}.npz"
            if path.is_file():
                try:
                    z = load_npz(path)
                    tab = PairTable(*(z[f] for f in PairTable.FIELDS))
                    if tab.inliers.shape == (len(meas), k):
                        # every computed pair into the memo: the columns as Python lists once (what .item() gives)
                        cols = [getattr(tab, f).tolist() for f in PairTable.FIELDS]
                        names, cand_l = meas.names, cand.tolist()
                        for i, j in zip(*np.nonzero(np.asarray(meas.valid)[:, :k] & (tab.status >= 0))):
                            self._memo[(names[i], cand_l[i][j])] = PairGeometry(*(c[i][j] for c in cols))
                        return tab
                except (OSError, ValueError, KeyError):
                    log.warning("unreadable verification cache %s: recomputing", path)
        tab = PairTable.empty(len(meas), k)
        with one_blas_thread():
            self._fill(tab, meas, query, refs, cand, k)
        if path is not None:
            atomic_save_npz(path, **{f: getattr(tab, f) for f in PairTable.FIELDS})
        return tab

    def _fill(self, tab: PairTable, meas: Measurements, query: LocalFeatureSet,
              refs: LocalFeatureSet | LocalFeatureSets, cand: np.ndarray, k: int) -> None:
        """The pair results of every frame's first ``k`` candidates into ``tab``. Frames
        are independent (a frame's pairs are its own; USAC is seeded per call), so
        :data:`VERIFY_THREADS` threads verify frames side by side (OpenCV and BLAS release
        the GIL); results are taken in frame order: the same table as one thread (test)."""
        import os
        from concurrent.futures import ThreadPoolExecutor
        n_threads = max(1, min(VERIFY_THREADS, os.cpu_count() or 1))
        frames = range(len(meas))
        def frame(i):
            return self._frame(meas, query, refs, cand, k, i)
        # each worker on one BLAS thread too (the caller's limit, set again in the thread)
        with ThreadPoolExecutor(n_threads, initializer=one_blas_thread) as pool:
            results = map(frame, frames) if n_threads == 1 else pool.map(frame, frames)  # in frame order
            for i, (row, timing) in zip(frames, results):
                for j, g, new in row:
                    if new:
                        self._memo[(meas.names[i], cand[i, j])] = g
                    tab.set(i, j, g)
                for a, b in timing.items():
                    self.timing[a] += b
                self.timing["frames"] += 1

    def _frame(self, meas: Measurements, query: LocalFeatureSet, refs, cand: np.ndarray, k: int, i: int):
        """Frame ``i``'s pair results ``[(j, PairGeometry, computed here)]`` and its timing."""
        cfg = self.cfg
        timing = defaultdict(float)
        row = []
        kq, dq_raw = query.get(i)
        dq = root_sift(dq_raw) if len(kq) else None
        todo = [j for j in range(k) if meas.valid[i, j] and (meas.names[i], cand[i, j]) not in self._memo]
        sims = {}
        if todo and dq is not None and cfg.matcher == "matmul" and len(kq) >= cfg.min_matches:
            t0 = time.perf_counter()
            feats = [refs.get(int(meas.ref_index[i, j])) for j in todo]
            dr = [self._root_sift_ref(cand[i, j], d) for j, (_, d) in zip(todo, feats)]
            big = dq @ np.concatenate(dr).T if sum(len(d) for d in dr) else np.zeros((len(dq), 0), np.float32)
            matched = ratio_matches_blocks(big, [len(d) for d in dr], cfg.ratio)
            sims = {j: (feats[n][0], matched[n]) for n, j in enumerate(todo)}
            timing["match_s"] += time.perf_counter() - t0
        n_ver = 0
        for j in range(k):
            if not meas.valid[i, j]:
                continue
            mk = (meas.names[i], cand[i, j])
            g = self._memo.get(mk)
            new = g is None
            if g is None:
                if cfg.stop_after_verified and n_ver >= cfg.stop_after_verified:
                    continue
                if j in sims:
                    kr, (iq, ir) = sims[j]
                    t1 = time.perf_counter()
                    g = two_view(kr[ir], kq[iq], self.camera, cfg) if len(kr) >= cfg.min_matches else \
                        PairGeometry.failed(0, FEW_MATCHES)
                    timing["geometry_s"] += time.perf_counter() - t1
                else:
                    kr, dr_raw = refs.get(int(meas.ref_index[i, j]))
                    if len(kq) < cfg.min_matches or len(kr) < cfg.min_matches:
                        g = PairGeometry.failed(0, FEW_MATCHES)
                    else:
                        t0 = time.perf_counter()
                        iq, ir = match_pair(dq_raw, dr_raw, cfg)
                        t1 = time.perf_counter()
                        g = two_view(kr[ir], kq[iq], self.camera, cfg)
                        timing["match_s"] += t1 - t0
                        timing["geometry_s"] += time.perf_counter() - t1
                timing["pairs"] += 1
            row.append((j, g, new))
            n_ver += bool(verified_mask(g, cfg))
        return row, timing

    def verify(self, meas: Measurements, query: LocalFeatureSet,
               refs: LocalFeatureSet | LocalFeatureSets) -> Measurements:
        """The verified measurements (see :mod:`carttrack.measurement`): the pair table
        (:meth:`pair_table`) applied by :func:`apply_verification`, the result cached too
        (:meth:`applied`)."""
        tab = self.pair_table(meas, query, refs)
        return self.applied(meas, tab)

    def applied(self, meas: Measurements, tab: PairTable) -> Measurements:
        """:func:`apply_verification` of ``meas`` and its pair table, kept on disk under
        ``CACHE/verification/applied/<key>.npz`` (atomic, checksummed) and read back on a
        later call: the per-frame re-ranking and pose refinement cost ~0.2 ms a frame
        (~1.4 s for a run's 7,124 calibration-pair frames, whose tables are cached). The
        key hashes everything the function reads: the candidates (poses, scores, validity,
        reference indices), the pair table, the camera, the verification settings and the
        code (:data:`APPLIED_SOURCES`). A damaged or mismatched entry is recomputed (logged)."""
        path = None
        if self.cache_dir is not None:
            arrays = {"pos_m": meas.pos_m, "heading_rad": meas.heading_rad, "score": meas.score,
                      "valid": meas.valid, "ref_index": meas.ref_index,
                      **{f"tab_{f}": getattr(tab, f) for f in PairTable.FIELDS}}
            key = stable_hash({"a": arrays_sha256(arrays), "camera": asdict(self.camera), "cfg": asdict(self.cfg),
                               "code": _applied_source_hash(), "v": 1})
            path = self.cache_dir / "verification" / "applied" / f"{key}.npz"
            if path.is_file():
                got = _read_applied(path, meas)
                if got is not None:
                    return got
                log.warning("unreadable applied-verification cache %s: recomputing", path)
        out = apply_verification(meas, tab, self.camera, self.cfg)
        if path is not None:
            ev = out.evidence
            atomic_save_npz(path, pos_m=out.pos_m, heading_rad=out.heading_rad, score=out.score, valid=out.valid,
                            ref_index=out.ref_index, inliers=ev.inliers, verified=ev.verified, refined=ev.refined,
                            refined_cov=ev.refined_cov)
        return out


APPLIED_SOURCES = ("verification.py", "camera.py", "../angles.py", "../measurement.py")


def _applied_source_hash() -> str:
    """Digest of the code :func:`apply_verification` runs (:data:`APPLIED_SOURCES`)."""
    here = Path(__file__).resolve().parent
    return code_digest(*(here / name for name in APPLIED_SOURCES))


def _read_applied(path: Path, meas: Measurements) -> Measurements | None:
    """The verified measurements of ``meas`` from an applied-verification entry; None
    when it is damaged or does not fit ``meas`` (N frames, K + 1 candidates)."""
    try:
        z = load_npz(path, require_checksum=True)
        n, k1 = len(meas), meas.k + 1
        shapes = {"pos_m": (n, k1, 2), "heading_rad": (n, k1), "score": (n, k1), "valid": (n, k1),
                  "ref_index": (n, k1), "inliers": (n, k1), "verified": (n, k1), "refined": (n,),
                  "refined_cov": (n, 3, 3)}
        if any(z[f].shape != shp for f, shp in shapes.items()):
            return None
        ev = GeometricEvidence(z["inliers"], z["verified"], z["refined"], z["refined_cov"])
        return Measurements(meas.names, meas.t_s, z["pos_m"], z["heading_rad"], z["score"], z["valid"], None,
                            z["ref_index"], meas.source + "/verified", ev, meas.odometry)
    except (OSError, ValueError, KeyError):  # CorruptCacheEntry is a ValueError
        return None


def apply_verification(meas: Measurements, tab: PairTable, camera: PinholeCamera, cfg: VerifySection) -> Measurements:
    """Re-rank, correct and refine every frame's candidates from its pair table."""
    n, kk = len(meas), meas.k
    kv = tab.inliers.shape[1]
    ver = np.zeros((n, kk), bool)
    ver[:, :kv] = verified_mask(tab, cfg) & meas.valid[:, :kv]
    inl = np.zeros((n, kk), np.int32)
    inl[:, :kv] = tab.inliers
    pad = lambda a, fill: np.concatenate([a, np.full((n, kk - kv), fill, a.dtype)], axis=1)  # noqa: E731
    yaw, bear, bok = pad(tab.raw_yaw_rad, 0.0), pad(tab.raw_bearing_rad, 0.0), pad(tab.bearing_ok, False)
    K1 = kk + 1
    pos = np.zeros((n, K1, 2))
    head = np.zeros((n, K1))
    score = np.zeros((n, K1))
    valid = np.zeros((n, K1), bool)
    ref = np.zeros((n, K1), np.int64)
    out_inl = np.zeros((n, K1), np.int32)
    out_ver = np.zeros((n, K1), bool)
    refined = np.zeros(n, bool)
    rcov = np.tile(np.eye(3), (n, 1, 1))
    for i in range(n):
        v = meas.valid[i]
        fr = refine_frame(meas.pos_m[i], meas.heading_rad[i], inl[i], ver[i], yaw[i], bear[i], bok[i], camera, cfg)
        order = fr.order[v[fr.order]]
        c = 0
        if fr.refined_pose is not None:
            b = order[0]
            pos[i, 0], head[i, 0] = fr.refined_pose[:2], fr.refined_pose[2]
            score[i, 0], ref[i, 0], out_inl[i, 0], out_ver[i, 0] = meas.score[i, b], meas.ref_index[i, b], \
                fr.refined_inliers, True
            valid[i, 0] = refined[i] = True
            rcov[i] = fr.refined_cov
            c = 1
        m = len(order)
        pos[i, c:c + m] = meas.pos_m[i, order]
        head[i, c:c + m] = fr.heading_rad[order]
        score[i, c:c + m] = meas.score[i, order]
        ref[i, c:c + m] = meas.ref_index[i, order]
        out_inl[i, c:c + m] = inl[i, order]
        out_ver[i, c:c + m] = ver[i, order]
        valid[i, c:c + m] = True
        if c + m < K1:  # padding repeats the last candidate, marked invalid
            last = c + m - 1
            pos[i, c + m:], head[i, c + m:], score[i, c + m:] = pos[i, last], head[i, last], score[i, last]
            ref[i, c + m:] = ref[i, c + m - 1]
    ev = GeometricEvidence(out_inl, out_ver, refined, rcov)
    return Measurements(meas.names, meas.t_s, pos, head, score, valid, None, ref, meas.source + "/verified", ev, meas.odometry)
