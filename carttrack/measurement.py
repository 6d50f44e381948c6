"""The measurement interface between localizers and trackers.

A localizer turns every frame of a video into ``K`` candidate poses with scores:
a :class:`Measurements` holds them for a whole sequence as arrays, so trackers can be
fast. Candidates are sorted best first (rank 0 = the localizer's own estimate).

* ``score``: similarity, higher is better (cosine similarity for retrieval, in
  [-1, 1]); comparable within one ``source`` only.
* ``valid``: False for padding when a frame has fewer than K candidates.
* ``cov``: optional (N, K, 3, 3) covariance of each candidate in (x_m, y_m,
  heading_rad), for localizers that know their uncertainty (regression, or an
  external file with covariance columns); None for retrieval.
* ``ref_index``: optional index of the reference frame each candidate came from.
* ``source``: provenance, e.g. ``"retrieval:effnet-lite0-<hash>"``.
* ``odometry``: optional :class:`~carttrack.odometry.Odometry` (relative motion between
  consecutive frames, from the images or the user); None when there is none.
* ``evidence``: optional :class:`GeometricEvidence` of the geometric verification
  (:mod:`carttrack.geometry.verification`); None when the candidates were not verified.

After verification the candidates themselves change, so that every consumer (a
tracker, ``best()``, a CSV) sees the verified measurement without reading anything
else: verified candidates come first (most essential-matrix inliers first), their
headings are the reference heading corrected by the measured relative yaw, and where
at least two verified references agree, candidate 0 is the pose refined from their
bearings (``evidence.refined``); candidates that did not verify keep their appearance
order and their reference pose. A frame whose candidates all fail verification (too
few matches, no parallax, a failed RANSAC) keeps its appearance-only candidates.

A :class:`Trajectory` is one pose per frame with an optional covariance: what a
tracker returns.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .angles import wrap_rad
from .odometry import Odometry


@dataclass(frozen=True)
class GeometricEvidence:
    """What the images say about each candidate beyond appearance (all arrays over the
    same (N, K) candidates as the :class:`Measurements` that holds them).

    * ``inliers`` (N, K) int: RANSAC inliers of the essential matrix between the query
      frame and the candidate's reference image (0: not verified, or not tried);
    * ``verified`` (N, K) bool: the candidate passed verification (enough inliers, a
      believable relative yaw); its heading is corrected by that yaw;
    * ``refined`` (N,) bool: candidate 0 is the pose refined from the bearings of >= 2
      verified references (position by intersecting them, heading the inlier-weighted
      mean of their corrected headings), not a reference pose;
    * ``refined_cov`` (N, 3, 3): covariance of that refined pose in (x_m, y_m,
      heading_rad), from the spread of the bearing lines and headings; an identity
      matrix where ``refined`` is False (never NaN).
    """

    inliers: np.ndarray
    verified: np.ndarray
    refined: np.ndarray
    refined_cov: np.ndarray

    def check(self, n: int, k: int) -> None:
        for nm, shape in (("inliers", (n, k)), ("verified", (n, k)), ("refined", (n,)), ("refined_cov", (n, 3, 3))):
            if getattr(self, nm).shape != shape:
                raise ValueError(f"evidence.{nm} has shape {getattr(self, nm).shape}, expected {shape}")

    def top(self, k: int) -> "GeometricEvidence":
        return GeometricEvidence(self.inliers[:, :k], self.verified[:, :k], self.refined, self.refined_cov)


@dataclass(frozen=True)
class Measurements:
    names: tuple[str, ...]
    t_s: np.ndarray           # (N,)
    pos_m: np.ndarray         # (N, K, 2)
    heading_rad: np.ndarray   # (N, K)
    score: np.ndarray         # (N, K)
    valid: np.ndarray         # (N, K) bool
    cov: np.ndarray | None = None        # (N, K, 3, 3)
    ref_index: np.ndarray | None = None  # (N, K) int
    source: str = ""
    evidence: GeometricEvidence | None = None
    odometry: Odometry | None = None   # relative motion between consecutive frames (carttrack.odometry)

    def __post_init__(self):
        n = len(self.names)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "heading_rad", wrap_rad(np.asarray(self.heading_rad, float)))
        if self.t_s.shape != (n,):
            raise ValueError(f"t_s has shape {self.t_s.shape}, expected ({n},)")
        k = self.pos_m.shape[1] if self.pos_m.ndim == 3 else -1
        if self.pos_m.shape != (n, k, 2) or k < 1:
            raise ValueError(f"pos_m has shape {self.pos_m.shape}, expected ({n}, K, 2)")
        for nm in ("heading_rad", "score", "valid"):
            if getattr(self, nm).shape != (n, k):
                raise ValueError(f"{nm} has shape {getattr(self, nm).shape}, expected ({n}, {k})")
        if self.cov is not None and self.cov.shape != (n, k, 3, 3):
            raise ValueError(f"cov has shape {self.cov.shape}, expected ({n}, {k}, 3, 3)")
        if self.evidence is not None:
            self.evidence.check(n, k)
        if self.odometry is not None:
            self.odometry.check(n)
        if n and not self.valid[:, 0].all():
            raise ValueError("every frame needs at least one candidate (valid[:, 0] must be True)")

    def __len__(self) -> int:
        return len(self.names)

    @property
    def k(self) -> int:
        return self.pos_m.shape[1]

    def top(self, k: int) -> "Measurements":
        k = min(k, self.k)
        return Measurements(self.names, self.t_s, self.pos_m[:, :k], self.heading_rad[:, :k], self.score[:, :k],
                            self.valid[:, :k], None if self.cov is None else self.cov[:, :k],
                            None if self.ref_index is None else self.ref_index[:, :k], self.source,
                            None if self.evidence is None else self.evidence.top(k), self.odometry)

    def best(self) -> "Trajectory":
        """The rank-0 candidate of every frame: the localizer's own per-frame estimate."""
        return Trajectory(self.names, self.t_s.copy(), self.pos_m[:, 0].copy(), self.heading_rad[:, 0].copy(),
                          None if self.cov is None else self.cov[:, 0].copy(), source=f"{self.source}/top1")


@dataclass(frozen=True)
class Trajectory:
    """One pose per frame, in time order, with an optional (N, 3, 3) covariance."""

    names: tuple[str, ...]
    t_s: np.ndarray
    pos_m: np.ndarray
    heading_rad: np.ndarray
    cov: np.ndarray | None = None
    source: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.names)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "heading_rad", wrap_rad(np.asarray(self.heading_rad, float)))
        if self.t_s.shape != (n,) or self.pos_m.shape != (n, 2) or self.heading_rad.shape != (n,):
            raise ValueError("Trajectory arrays must have shapes (N,), (N, 2), (N,)")
        if self.cov is not None and self.cov.shape != (n, 3, 3):
            raise ValueError(f"cov has shape {self.cov.shape}, expected ({n}, 3, 3)")

    def __len__(self) -> int:
        return len(self.names)
