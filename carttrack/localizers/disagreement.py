"""Per-frame covariance of a regressor from its disagreement with retrieval on its own features.

A regressor (PoseNet, the SVRs) gives one pose per frame. Its constant covariance
(:func:`carttrack.localizers.training.calibrate_cov`, on the validation video) treats
every frame alike, but its errors are not alike: where the regressed position and the
nearest reference frame *in the regressor's own feature space* (1-NN, cosine) are metres
apart, the regression is often metres off. On PoseNet's fold 6 the Spearman correlation
between the error and this disagreement is 0.82 on the validation video and 0.85 on the
test video; the error's RMS per quintile of it goes 1.4 -> 7.7 m and 0.8 -> 4.2 m
(``evaluation/results_regression_cov.md``).

``cov_scale = "nn-disagreement"`` turns it into a per-frame covariance:

* **cue**: ``cue_m = |regressed position - position of the 1-NN reference frame|``, the
  reference frames' features from the same model as the query's (the final model for a
  query; the validation model, trained without the validation video, for calibration).
* **calibration, on the validation video only** (the constant covariance's frames): the
  frames are split into ``bins`` quantile bins of the cue. In each bin, the squared
  Mahalanobis distances of the residuals under the constant covariance, position (2 dof)
  and heading (1 dof) apart, give the bin's squared scale as their median over the median
  of the chi-square law (``2 ln 2`` for 2 dof, 0.4549 for 1 dof): a robust second moment,
  like the MinCovDet core of the constant covariance; the gross errors stay the tracker's
  heavy-tailed model's business. The scales are made non-decreasing in the cue (a running
  maximum over the bins) and interpolated linearly between the bins' median cues (held
  constant beyond them).
* **per frame**: ``cov_i = S_i cov S_i`` with ``S_i = diag(s_pos, s_pos, s_head)``, every factor
  held in [:data:`MIN_FACTOR`, :data:`MAX_FACTOR`] (a validation video the regressor fits
  exactly would otherwise give a zero covariance; the fitted factors of the five folds lie in
  0.24-5.4, ``evaluation/results_regression_cov.md``).

With fewer than :data:`MIN_FRAMES` validation frames the scale is 1 everywhere (logged):
the constant covariance. ``cov_scale = "constant"`` is the covariance before this module.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..data import Video
from .retrieval import RetrievalIndex

log = logging.getLogger(__name__)

COV_SCALES = ("nn-disagreement", "constant")
DEFAULT_COV_SCALE = "nn-disagreement"
DEFAULT_BINS = 10
MIN_FRAMES = 50
MIN_FACTOR, MAX_FACTOR = 0.05, 20.0  # bounds of the std factors
CHI2_MEDIAN = {1: 0.454936423119572, 2: 2.0 * np.log(2.0)}  # medians of chi-square with 1 and 2 dof


def check_cov_scale(cov_scale: str) -> str:
    if cov_scale not in COV_SCALES:
        raise ValueError(f"unknown cov_scale {cov_scale!r}; choose from {', '.join(COV_SCALES)}")
    return cov_scale


@dataclass(frozen=True)
class CueScale:
    """Std factors of position and heading as a non-decreasing function of the cue (m):
    knots ``cue_m`` (increasing), factors ``pos`` and ``head`` at the knots."""
    cue_m: np.ndarray
    pos: np.ndarray
    head: np.ndarray

    @classmethod
    def identity(cls) -> "CueScale":
        return cls(np.zeros(1), np.ones(1), np.ones(1))

    @classmethod
    def fit(cls, cue_m: np.ndarray, res: np.ndarray, cov: np.ndarray, bins: int = DEFAULT_BINS) -> "CueScale":
        """Fitted on validation frames: their cue (N,), residuals (N, 3) = (dx_m, dy_m,
        dheading_rad) and the constant covariance (3, 3) they scale."""
        cue_m = np.asarray(cue_m, float)
        res = np.asarray(res, float)
        if cue_m.ndim != 1 or res.shape != (len(cue_m), 3):
            raise ValueError(f"cue (N,) and residuals (N, 3) expected (got {cue_m.shape} and {res.shape})")
        if int(bins) < 1:
            raise ValueError(f"bins must be at least 1 (got {bins})")
        ok = np.isfinite(cue_m) & np.isfinite(res).all(axis=1)
        if int(ok.sum()) < MIN_FRAMES:
            log.warning("per-frame covariance: %d usable validation frames (< %d): the constant covariance",
                        int(ok.sum()), MIN_FRAMES)
            return cls.identity()
        cue_m, res = cue_m[ok], res[ok]
        m2_pos = np.einsum("ni,ij,nj->n", res[:, :2], np.linalg.inv(cov[:2, :2]), res[:, :2])
        m2_head = res[:, 2] ** 2 / cov[2, 2]
        order = np.argsort(cue_m, kind="stable")
        groups = [g for g in np.array_split(order, int(bins)) if len(g)]
        knots = np.array([np.median(cue_m[g]) for g in groups])
        pos = np.array([np.median(m2_pos[g]) for g in groups]) / CHI2_MEDIAN[2]
        head = np.array([np.median(m2_head[g]) for g in groups]) / CHI2_MEDIAN[1]
        keep = np.r_[True, np.diff(knots) > 0]  # equal cues (ties across bins): the first knot
        return cls(knots[keep], np.clip(np.sqrt(np.maximum.accumulate(pos)), MIN_FACTOR, MAX_FACTOR)[keep],
                   np.clip(np.sqrt(np.maximum.accumulate(head)), MIN_FACTOR, MAX_FACTOR)[keep])

    def factors(self, cue_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cue_m = np.asarray(cue_m, float)
        return np.interp(cue_m, self.cue_m, self.pos), np.interp(cue_m, self.cue_m, self.head)

    def covariances(self, cov: np.ndarray, cue_m: np.ndarray) -> np.ndarray:
        """(N, 3, 3): ``S_i cov S_i`` per frame."""
        sp, sh = self.factors(cue_m)
        s = np.stack([sp, sp, sh], axis=1)
        return np.asarray(cov, float)[None] * s[:, :, None] * s[:, None, :]

    def describe(self) -> dict:
        return {"cue_m": np.round(self.cue_m, 3).tolist(), "pos": np.round(self.pos, 3).tolist(),
                "head": np.round(self.head, 3).tolist()}


class DisagreementCov:
    """The fitted per-frame covariance of one regressor: the reference frames' features
    from the final model (a :class:`~carttrack.localizers.retrieval.RetrievalIndex`, for
    the cue of a query) and the scale fitted on the validation video."""

    def __init__(self, scale: CueScale, index: RetrievalIndex, val_cue_m: np.ndarray | None = None):
        self.scale = scale
        self.index = index
        self.val_cue_m = val_cue_m  # the validation frames' cue (their covariances: :meth:`validation_covariances`)

    @classmethod
    def fit(cls, cov: np.ndarray, val_video: Video, val_res: np.ndarray, val_feat: np.ndarray,
            train_videos: list[Video], train_feats: list[np.ndarray], reference: list[Video],
            ref_feats: list[np.ndarray], bins: int = DEFAULT_BINS) -> "DisagreementCov":
        """``val_res``: the validation model's residuals on the validation video (so its
        predictions are the labels plus them); ``val_feat`` / ``train_feats``: the
        validation model's features of the validation and training videos; ``ref_feats``:
        the final model's features of every reference video."""
        val_pred = np.asarray(val_video.pos_m, float) + np.asarray(val_res, float)[:, :2]
        cue = cue_m(val_pred, val_feat, RetrievalIndex.from_videos(train_videos, train_feats))
        scale = CueScale.fit(cue, val_res, cov, bins)
        log.info("per-frame covariance from the 1-NN disagreement: %s", scale.describe())
        return cls(scale, RetrievalIndex.from_videos(reference, ref_feats), cue)

    def validation_covariances(self, cov: np.ndarray) -> np.ndarray:
        """(N, 3, 3) per-frame covariances of the validation frames the scale was fitted on."""
        return self.scale.covariances(cov, self.val_cue_m)

    def covariances(self, cov: np.ndarray, pred_pos_m: np.ndarray, query_feat: np.ndarray) -> np.ndarray:
        return self.scale.covariances(cov, cue_m(pred_pos_m, query_feat, self.index))


def cue_m(pred_pos_m: np.ndarray, query_feat: np.ndarray, index: RetrievalIndex) -> np.ndarray:
    """(N,) distance (m) from each regressed position to the position of the query's
    most similar reference frame of ``index`` (its 1-NN: the retrieval localizers' search)."""
    idx, _ = index.top_k(query_feat, 1)
    return np.linalg.norm(np.asarray(pred_pos_m, float) - index.pos_m[idx[:, 0]], axis=1)
