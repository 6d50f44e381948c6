"""SVR TRIPLET / SVR POSENET: RBF-kernel support vector regression of the pose.

Four independent ``sklearn.svm.SVR(kernel="rbf")`` regress x, y, u, v from a learned
feature (triplet embedding or PoseNet's internal features, both L2-normalised);
(u, v) is renormalised to a heading. Targets are standardised; the SVR tube is
``eps_m`` (metres) for x, y and ``eps_uv`` for u, v, in standardised units.

Fitting (on the fold's reference videos only):

1. the feature provider returns a *validation model* (trained without the
   validation video, the last reference video) and the final model;
2. C and gamma per target, ``C in c_grid``, ``gamma = g / median squared distance`` for
   ``g in gamma_grid``, on ``grid_samples`` frames of the training videos drawn uniformly
   (seeded), with the validation model's features. ``select`` says how:

   * ``"validation"`` (SVR POSENET's default since 2026-12-17, ``evaluation/results_svr_selection.md``):
     every (C, gamma) is fitted on those frames and scored by mean squared error (standardised
     units) on **every frame of the validation video**. Its features come from a model that
     never saw it, as the test video's come from the final model: the score has the shift
     between in-sample (training) and out-of-sample (query) features that the final SVRs meet.
   * ``"cv"`` (the default before; SVR TRIPLET's still, :data:`ROW_DEFAULTS`, with the old grids
     :data:`LEGACY_CV`): grouped cross-validation, one fold per training video,
     scored by mean squared error. The features of every CV fold are in-sample (the feature
     model was trained on all those videos), so this score is biased: it chose the grid's
     lowest C for SVR POSENET and its highest for SVR TRIPLET.

   Ties go to the smaller gamma, then the smaller C (the first minimum in grid order);
3. the SVRs with the chosen (C, gamma) fitted on the training videos predict the
   validation video: its residuals calibrate the covariance (with ``select="validation"``
   the same video also chose (C, gamma): one selection among ``len(c_grid) *
   len(gamma_grid)`` per target, a small optimism);
4. the final SVRs are fitted on the final model's features of every reference frame
   (at most ``fit_samples``, an even stride, if set).

5. the covariance per frame (``cov_scale = "nn-disagreement"``, the default): the constant
   covariance scaled by the disagreement between the regressed position and the 1-NN
   reference frame in the same features, fitted on the validation video
   (:mod:`carttrack.localizers.disagreement`); ``"constant"``: one covariance for every frame.

The fitted SVRs are stored as arrays (support vectors, dual coefficients,
intercept, gamma) under ``CACHE/models`` and evaluated with numpy. The cache key holds
every option but ``cov_method``; ``select="cv"`` stays out of it, so with
:data:`LEGACY_CV` (the grids and samples of the old default) the SVRs cached before the
option existed keep their keys.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass

import numpy as np

from ..cache import stable_hash
from ..data import Video
from ..errors import ConfigError
from ..measurement import Measurements
from .disagreement import DEFAULT_COV_SCALE, DisagreementCov, check_cov_scale
from .training import COV_METHODS, DEFAULT_COV_METHOD, ModelCache, calibrate_cov, labels_xyuv, regression_measurements, residuals, \
    validation_measurements, xyuv_to_pose

log = logging.getLogger(__name__)

TARGETS = ("x", "y", "u", "v")
SELECT_METHODS = ("validation", "cv")


@dataclass(frozen=True)
class SVRConfig:
    c_grid: tuple = (0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0)
    gamma_grid: tuple = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
    eps_m: float = 0.1
    eps_uv: float = 0.05
    grid_samples: int = 3000
    fit_samples: int | None = None
    cache_mb: float = 500.0
    select: str = "validation"  # "validation" or "cv" (see the module docstring)
    cov_method: str = DEFAULT_COV_METHOD  # calibration of the covariance (training.calibrate_cov); not a model key
    cov_scale: str = DEFAULT_COV_SCALE    # per-frame covariance (disagreement.py) or "constant"; not a model key

    def __post_init__(self):
        for key in ("c_grid", "gamma_grid"):  # lists (TOML, JSON options) become float tuples
            object.__setattr__(self, key, tuple(float(c) for c in getattr(self, key)))
        if self.cov_method not in COV_METHODS:
            raise ValueError(f"unknown cov_method {self.cov_method!r}; choose from {', '.join(COV_METHODS)}")
        check_cov_scale(self.cov_scale)
        if self.select not in SELECT_METHODS:
            raise ValueError(f"unknown SVR select {self.select!r}; choose from {', '.join(SELECT_METHODS)}")
        for key in ("c_grid", "gamma_grid"):
            grid = getattr(self, key)
            if not grid or min(grid) <= 0 or list(grid) != sorted(set(grid)):
                raise ValueError(f"SVR {key} must be a non-empty increasing list of positive numbers "
                                 f"(got {list(grid)})")
        if int(self.grid_samples) < 2:
            raise ValueError(f"SVR grid_samples must be at least 2 (got {self.grid_samples})")


# The default until 2026-12-17: grouped CV on 1,500 frames over a 3 x 4 grid (its SVRs keep their cache keys).
LEGACY_CV = {"c_grid": (1.0, 10.0, 100.0), "gamma_grid": (0.125, 0.5, 2.0, 8.0), "grid_samples": 1500,
             "select": "cv"}

# Per-row defaults where a row differs from SVRConfig's, key by key (an option given by the caller wins).
# SVR TRIPLET keeps the grouped CV: pooled over the five folds the validation selection was 0.03 m worse
# (2.63 -> 2.65 m; worse on folds 2, 4, 6), its validation-video scores flat (evaluation/results_svr_selection.md).
ROW_DEFAULTS = {"svr-triplet": LEGACY_CV}


def median_sq_dist(X: np.ndarray, rng: np.random.Generator, n: int = 1000) -> float:
    idx = rng.choice(len(X), size=min(n, len(X)), replace=False)
    A = X[idx].astype(np.float64)
    sq = (A ** 2).sum(1)
    D = sq[:, None] + sq[None, :] - 2 * A @ A.T
    v = D[np.triu_indices(len(A), 1)]
    med = float(np.median(v)) if len(v) else 1.0
    return med if med > 1e-12 else 1.0


class _SVRSet:
    """Four fitted RBF SVRs as arrays (numpy prediction) + target scaling."""

    def __init__(self, arrays: dict):
        self.a = arrays

    @classmethod
    def fit(cls, X: np.ndarray, Y: np.ndarray, params: list[tuple[float, float]], cfg: SVRConfig) -> "_SVRSet":
        from sklearn.svm import SVR
        mu, sd = Y.mean(0), Y.std(0) + 1e-9
        Z = (Y - mu) / sd
        out = {"y_mean": mu, "y_std": sd}
        for j, (C, gamma) in enumerate(params):
            eps = (cfg.eps_m if j < 2 else cfg.eps_uv) / sd[j]
            m = SVR(kernel="rbf", C=C, gamma=gamma, epsilon=eps, cache_size=cfg.cache_mb).fit(X, Z[:, j])
            out[f"sv{j}"] = m.support_vectors_.astype(np.float32)
            out[f"coef{j}"] = m.dual_coef_.ravel().astype(np.float64)
            out[f"b{j}"] = np.array(float(m.intercept_[0]))
            out[f"gamma{j}"] = np.array(float(gamma))
            out[f"C{j}"] = np.array(float(C))
        return cls(out)

    def predict(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, np.float32)
        out = np.empty((len(X), 4))
        xs = (X.astype(np.float64) ** 2).sum(1)
        for j in range(4):
            sv = self.a[f"sv{j}"]
            ss = (sv.astype(np.float64) ** 2).sum(1)
            g = float(self.a[f"gamma{j}"])
            for s in range(0, len(X), 1024):
                d2 = np.maximum(xs[s:s + 1024, None] + ss[None, :] - 2.0 * (X[s:s + 1024] @ sv.T), 0.0)
                out[s:s + 1024, j] = np.exp(-g * d2) @ self.a[f"coef{j}"] + float(self.a[f"b{j}"])
        return out * self.a["y_std"] + self.a["y_mean"]

    @property
    def nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.a.values()))

    @property
    def n_support(self) -> list[int]:
        return [int(len(self.a[f"sv{j}"])) for j in range(4)]


def _grid_sample(X: np.ndarray, Y: np.ndarray, cfg: SVRConfig, rng: np.random.Generator):
    """The frames both selections search on: ``grid_samples`` rows of (X, Y) drawn
    uniformly (seeded, in order), the targets' mean and std, the standardised targets and
    the gamma unit (1 / median squared distance): ``(idx, Xs, mu, sd, Z, g0)``."""
    n = min(cfg.grid_samples, len(X))
    idx = np.sort(rng.choice(len(X), size=n, replace=False))
    Xs, Ys = X[idx], Y[idx]
    mu, sd = Ys.mean(0), Ys.std(0) + 1e-9
    return idx, Xs, mu, sd, (Ys - mu) / sd, 1.0 / median_sq_dist(Xs, rng)


def grid_search(X: np.ndarray, Y: np.ndarray, groups: np.ndarray, cfg: SVRConfig, rng: np.random.Generator
                ) -> tuple[list[tuple[float, float]], dict]:
    """Best (C, gamma) per target by grouped CV on a uniform subsample."""
    from sklearn.model_selection import GridSearchCV, GroupKFold
    from sklearn.svm import SVR
    idx, Xs, mu, sd, Z, g0 = _grid_sample(X, Y, cfg, rng)
    gs = groups[idx]
    grid = {"C": [float(c) for c in cfg.c_grid], "gamma": [float(g) * g0 for g in cfg.gamma_grid]}
    n_groups = len(np.unique(gs))
    chosen, report = [], {}
    for j, t in enumerate(TARGETS):
        eps = (cfg.eps_m if j < 2 else cfg.eps_uv) / sd[j]
        if n_groups >= 2:
            gs_cv = GridSearchCV(SVR(kernel="rbf", epsilon=eps, cache_size=cfg.cache_mb), grid,
                                 cv=GroupKFold(n_splits=n_groups), scoring="neg_mean_squared_error", n_jobs=1)
            gs_cv.fit(Xs, Z[:, j], groups=gs)
            C, gamma = gs_cv.best_params_["C"], gs_cv.best_params_["gamma"]
            report[t] = {"C": C, "gamma": gamma / g0, "cv_mse_std_units": float(-gs_cv.best_score_)}
        else:  # one training video: no grouped CV possible, take the grid's centre
            C, gamma = grid["C"][len(grid["C"]) // 2], grid["gamma"][len(grid["gamma"]) // 2]
            report[t] = {"C": C, "gamma": gamma / g0, "cv_mse_std_units": None}
        report[t]["edge"] = _edges(grid["gamma"].index(gamma), grid["C"].index(C), len(grid["gamma"]), len(grid["C"]))
        chosen.append((float(C), float(gamma)))
    report["gamma_unit"] = g0
    report["select"] = "cv"
    return chosen, report


def _edges(a: int, b: int, n_gamma: int, n_c: int) -> list[str]:
    """Which edges of the grid the choice (gamma index a, C index b) sits on."""
    out = []
    if n_c > 1 and b == 0:
        out.append("lowest C")
    if n_c > 1 and b == n_c - 1:
        out.append("highest C")
    if n_gamma > 1 and a == 0:
        out.append("lowest gamma")
    if n_gamma > 1 and a == n_gamma - 1:
        out.append("highest gamma")
    return out


def validation_search(X: np.ndarray, Y: np.ndarray, Xval: np.ndarray, Yval: np.ndarray, cfg: SVRConfig,
                      rng: np.random.Generator) -> tuple[list[tuple[float, float]], dict]:
    """Best (C, gamma) per target by mean squared error (standardised units) on a held-out
    video: every grid point is fitted on ``grid_samples`` frames of (X, Y) drawn uniformly
    and predicts every frame of (Xval, Yval). One kernel matrix per gamma serves every C and
    target (``SVR(kernel="precomputed")``: the same fit as ``kernel="rbf"``)."""
    from sklearn.metrics.pairwise import rbf_kernel
    from sklearn.svm import SVR
    if len(Xval) == 0:
        raise ValueError("validation selection needs frames in the validation video")
    idx, Xs, mu, sd, Z, g0 = _grid_sample(X, Y, cfg, rng)
    n = len(idx)
    Xs = np.asarray(Xs, np.float64)
    Xv = np.asarray(Xval, np.float64)
    Zv = (np.asarray(Yval, float) - mu) / sd
    cs, gs = [float(c) for c in cfg.c_grid], [float(g) for g in cfg.gamma_grid]
    mse = np.empty((len(TARGETS), len(gs), len(cs)))
    for a, g in enumerate(gs):
        K = rbf_kernel(Xs, Xs, gamma=g * g0)
        Kv = rbf_kernel(Xv, Xs, gamma=g * g0)
        for b, C in enumerate(cs):
            for j in range(len(TARGETS)):
                eps = (cfg.eps_m if j < 2 else cfg.eps_uv) / sd[j]
                m = SVR(kernel="precomputed", C=C, epsilon=eps, cache_size=cfg.cache_mb).fit(K, Z[:, j])
                mse[j, a, b] = float(np.mean((m.predict(Kv) - Zv[:, j]) ** 2))
    chosen, report = [], {}
    for j, t in enumerate(TARGETS):
        a, b = np.unravel_index(int(np.argmin(mse[j])), mse[j].shape)
        C, g = cs[b], gs[a]
        edges = _edges(a, b, len(gs), len(cs))
        if edges:
            log.warning("SVR %s: validation choice C=%g, gamma=%g is on the grid's edge (%s)", t, C, g,
                        ", ".join(edges))
        report[t] = {"C": C, "gamma": g, "val_mse_std_units": float(mse[j, a, b]), "edge": edges}
        chosen.append((C, g * g0))
    report.update(gamma_unit=g0, select="validation", grid_frames=int(n), val_frames=int(len(Xv)),
                  val_mse={"C": cs, "gamma": gs, "mse": np.round(mse, 5).tolist()})
    return chosen, report


class SVRLocalizer:
    """RBF SVR on a learned feature; K=1 measurements with a calibrated covariance."""

    kind = "regression"

    def __init__(self, provider, name: str, seed: int = 0, cache_dir=None, progress: bool = False, **cfg):
        self.provider = provider
        self.name = name
        self.seed = int(seed)
        self.cfg = SVRConfig(**{**ROW_DEFAULTS.get(name, {}), **cfg})  # checks its values
        self.models = ModelCache(cache_dir if cache_dir is not None else provider.store.cache_dir)
        self.progress = progress
        self.svr: _SVRSet | None = None
        self.cov: np.ndarray | None = None
        self.report: dict = {}
        self.train_cpu_s = 0.0
        self.svr_cpu_s = 0.0
        self.trained = False
        self._features = None
        self.per_frame_cov: DisagreementCov | None = None

    def train_params(self) -> dict:
        cfg = asdict(self.cfg)
        cfg.pop("cov_method")  # the covariance is calibrated from the stored validation residuals
        cfg.pop("cov_scale")
        if cfg["select"] == "cv":  # the selection before the option existed: the old keys
            cfg.pop("select")
        return {"cfg": cfg, "seed": self.seed, "provider": self.provider.train_params(), "v": 1}

    @property
    def source(self) -> str:
        p = self.train_params()
        if self.cfg.cov_method != "mcd":
            p = {**p, "cov": self.cfg.cov_method}
        if self.cfg.cov_scale != "constant":
            p = {**p, "cov_scale": self.cfg.cov_scale}
        return f"regression:{self.name}-{stable_hash(p)}"

    @property
    def model_nbytes(self) -> int:
        """SVR arrays plus the feature model they sit on."""
        return (self.svr.nbytes if self.svr is not None else 0) + int(self.provider.model_nbytes)

    def fit(self, reference: list[Video]) -> "SVRLocalizer":
        for v in reference:
            if not v.labelled:
                raise ValueError(f"reference video {v.video_id} has no labels")
        val_feat, feat, train_v, val_v = self.provider.fit_split(reference)
        self._features = feat
        self._split = (val_feat, train_v, val_v, list(reference))
        self.per_frame_cov = None  # fitted on the first localize
        path = self.models.path("svr", self.train_params(), self.models.reference_key(reference), "npz")
        z = self.models.load_npz(path)
        if z is not None and "val_res" not in z:
            log.info("%s: cached SVRs without validation residuals: refitting", self.name)
            z = None
        self.trained = z is None or self.provider.trained
        if z is None:
            t0 = time.process_time()
            rng = np.random.default_rng(self.seed)
            Xtr = np.concatenate([val_feat(v) for v in train_v])
            Ytr = labels_xyuv(train_v)
            Xval = val_feat(val_v)
            if self.cfg.select == "cv":
                groups = np.concatenate([np.full(len(v), v.video_id) for v in train_v])
                params, report = grid_search(Xtr, Ytr, groups, self.cfg, rng)
            else:
                params, report = validation_search(Xtr, Ytr, Xval, labels_xyuv([val_v]), self.cfg, rng)
            report["select_cpu_s"] = time.process_time() - t0
            if self.progress:
                print(f"  {self.name} grid search: " + ", ".join(
                    f"{t}: C={report[t]['C']:g} gamma={report[t]['gamma']:g}" for t in TARGETS), flush=True)
            val_svr = _SVRSet.fit(*self._subsample(Xtr, Ytr), params, self.cfg)
            pos, head = xyuv_to_pose(val_svr.predict(Xval))
            val_res = residuals(pos, head, val_v)
            cov = calibrate_cov(val_res, seed=self.seed)
            X = np.concatenate([feat(v) for v in reference])
            final = _SVRSet.fit(*self._subsample(X, labels_xyuv(reference)), params, self.cfg)
            z = dict(final.a, cov=cov, val_res=val_res, val_video=np.array(val_v.video_id),
                     report=np.array(json.dumps(report)), train_cpu_s=np.array(time.process_time() - t0))
            self.models.save_npz(path, **z)
        self.svr_cpu_s = float(z["train_cpu_s"])
        self.train_cpu_s = self.svr_cpu_s + float(self.provider.train_cpu_s)
        self.val_residuals = np.asarray(z["val_res"], float)
        self.cov = calibrate_cov(self.val_residuals, seed=self.seed, method=self.cfg.cov_method)
        self.report = json.loads(str(z["report"]))
        self.svr = _SVRSet({k: v for k, v in z.items() if k not in ("cov", "val_res", "val_video", "report", "train_cpu_s")})
        return self

    def _subsample(self, X, Y):
        m = self.cfg.fit_samples
        if m is None or len(X) <= m:
            return X, Y
        idx = np.round(np.linspace(0, len(X) - 1, m)).astype(np.int64)
        return X[idx], Y[idx]

    def predict(self, video: Video) -> np.ndarray:
        if self.svr is None:
            raise RuntimeError("call fit() before localize()")
        return self.svr.predict(self._features(video))

    def validation_run(self) -> tuple[Measurements, Video, list[Video]]:
        """(the validation SVRs' measurements of the validation video, that video, the
        training videos): a run against references that exclude it, as a query's is."""
        if self.svr is None:
            raise RuntimeError("call fit() first")
        _, train_v, val_v, _ = self._split
        pfc = self._per_frame_cov()
        cov = self.cov if pfc is None else pfc.validation_covariances(self.cov)
        return validation_measurements(val_v, self.val_residuals, cov, self.source), val_v, list(train_v)

    def _per_frame_cov(self) -> DisagreementCov | None:
        if self.cfg.cov_scale == "nn-disagreement" and self.per_frame_cov is None:
            val_feat, train_v, val_v, reference = self._split
            self.per_frame_cov = DisagreementCov.fit(
                self.cov, val_v, self.val_residuals, val_feat(val_v), train_v, [val_feat(v) for v in train_v],
                reference, [self._features(v) for v in reference])
        return self.per_frame_cov

    def localize(self, video: Video) -> Measurements:
        if self.svr is None:
            raise RuntimeError("call fit() before localize()")
        pfc = self._per_frame_cov()
        if pfc is None:
            return regression_measurements(video, self.predict(video), self.cov, self.source)
        feat = self._features(video)  # once, for the regression and the cue
        pred = self.svr.predict(feat)
        return regression_measurements(video, pred, pfc.covariances(self.cov, xyuv_to_pose(pred)[0], feat),
                                       self.source)

    def localize_tc(self, video: Video, radius_m: float = 4.0) -> Measurements:
        raise ConfigError(f"the temporal constraint searches a retrieval index; {self.name} is a regressor")
