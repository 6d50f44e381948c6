"""SVR model selection (carttrack.localizers.svr): validation-video selection, grouped CV, cache keys."""
from __future__ import annotations

import numpy as np
import pytest

from carttrack.localizers import svr as svrmod
from carttrack.localizers.svr import LEGACY_CV, SVRConfig, SVRLocalizer, median_sq_dist, validation_search


def _data(seed: int, n: int, shift: float = 0.0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 4)) + shift
    Y = np.column_stack([3 * np.sin(X[:, 0]) + X[:, 1], X[:, 1] * X[:, 2], np.cos(X[:, 3]), np.sin(X[:, 3])])
    return X.astype(np.float32), Y


def test_validation_search_is_the_brute_force_argmin_of_rbf_svrs():
    """The precomputed-kernel search picks, per target, the (C, gamma) whose kernel="rbf" SVR fitted
    on the drawn frames has the lowest MSE on the validation set; ties to the first in grid order."""
    from sklearn.svm import SVR
    X, Y = _data(0, 120)
    Xv, Yv = _data(1, 50, shift=0.3)
    cfg = SVRConfig(c_grid=(0.1, 1.0, 10.0), gamma_grid=(0.1, 1.0, 10.0), grid_samples=90)
    params, rep = validation_search(X, Y, Xv, Yv, cfg, np.random.default_rng(5))
    rng = np.random.default_rng(5)  # the same draws as the search
    idx = np.sort(rng.choice(len(X), size=90, replace=False))
    Xs, Ys = X[idx].astype(np.float64), Y[idx]
    g0 = 1.0 / median_sq_dist(Xs, rng)
    assert rep["gamma_unit"] == pytest.approx(g0) and rep["select"] == "validation" and rep["grid_frames"] == 90
    mu, sd = Ys.mean(0), Ys.std(0) + 1e-9
    for j, t in enumerate(("x", "y", "u", "v")):
        eps = (cfg.eps_m if j < 2 else cfg.eps_uv) / sd[j]
        scores = np.array([[np.mean((SVR(kernel="rbf", C=C, gamma=g * g0, epsilon=eps).fit(Xs, (Ys[:, j] - mu[j]) / sd[j])
                                     .predict(Xv.astype(np.float64)) - (Yv[:, j] - mu[j]) / sd[j]) ** 2)
                             for C in cfg.c_grid] for g in cfg.gamma_grid])
        assert np.allclose(rep["val_mse"]["mse"][j], scores, atol=1e-4)
        a, b = np.unravel_index(int(np.argmin(scores)), scores.shape)
        assert (rep[t]["C"], rep[t]["gamma"]) == (cfg.c_grid[b], cfg.gamma_grid[a])
        assert params[j] == pytest.approx((cfg.c_grid[b], cfg.gamma_grid[a] * g0))
        assert rep[t]["val_mse_std_units"] == pytest.approx(scores[a, b], abs=1e-4)


def test_validation_search_reports_edges_and_is_deterministic():
    X, Y = _data(0, 80)
    Xv, Yv = _data(1, 30)
    cfg = SVRConfig(c_grid=(1e-4,), gamma_grid=(1e-3, 1.0), grid_samples=60)  # C this small: the mean, a flat score
    a = validation_search(X, Y, Xv, Yv, cfg, np.random.default_rng(0))
    b = validation_search(X, Y, Xv, Yv, cfg, np.random.default_rng(0))
    assert a == b
    assert svrmod._edges(0, 0, 3, 3) == ["lowest C", "lowest gamma"]
    assert svrmod._edges(2, 2, 3, 3) == ["highest C", "highest gamma"]
    assert svrmod._edges(1, 1, 3, 3) == [] and svrmod._edges(0, 0, 1, 1) == []
    assert all(set(a[1][t]["edge"]) <= {"lowest gamma", "highest gamma"} for t in ("x", "y", "u", "v"))
    with pytest.raises(ValueError, match="validation video"):
        validation_search(X, Y, Xv[:0], Yv[:0], cfg, np.random.default_rng(0))


class _Provider:
    """A feature provider whose features are the labels plus noise (no training)."""
    store = None
    trained = False
    train_cpu_s = 0.0
    model_nbytes = 0

    def train_params(self):
        return {"fake": 1}


def test_cache_key_names_the_selection_and_keeps_the_legacy_keys(tmp_path):
    def params(**cfg):
        return SVRLocalizer(_Provider(), "svr-x", cache_dir=tmp_path, **cfg).train_params()

    legacy = params(**LEGACY_CV)
    assert "select" not in legacy["cfg"]  # the keys of the SVRs cached before the option existed
    assert legacy["cfg"] == {"c_grid": (1.0, 10.0, 100.0), "gamma_grid": (0.125, 0.5, 2.0, 8.0), "eps_m": 0.1,
                             "eps_uv": 0.05, "grid_samples": 1500, "fit_samples": None, "cache_mb": 500.0}
    default = params()
    assert default["cfg"]["select"] == "validation"
    keys = {str(p) for p in (legacy, default, params(select="validation", **{k: v for k, v in LEGACY_CV.items()
                                                                             if k != "select"}),
                              params(grid_samples=1500), params(c_grid=[1, 10]), params(select="cv"))}
    assert len(keys) == 6  # every option that changes the SVRs changes the key
    assert params(cov_method="full") == default  # the covariance calibration is not a model key


@pytest.mark.parametrize("cfg, rule", [({"select": "test"}, "unknown SVR select"),
                                       ({"c_grid": []}, "c_grid must be"),
                                       ({"gamma_grid": [1.0, -2.0]}, "gamma_grid must be"),
                                       ({"c_grid": [10, 1]}, "c_grid must be"),
                                       ({"gamma_grid": [1, 1]}, "gamma_grid must be"),
                                       ({"grid_samples": 1}, "grid_samples must be")])
def test_bad_selection_options_are_one_line_errors(cfg, rule, tmp_path):
    with pytest.raises(ValueError, match=rule) as e:
        SVRLocalizer(_Provider(), "svr-x", cache_dir=tmp_path, **cfg)
    assert "\n" not in str(e.value)


def test_fit_selects_on_the_validation_video_only(tmp_path, monkeypatch):
    """fit() with select="validation" scores the grid on the provider's validation video (the
    validation model's features) and never the grouped CV; select="cv" the reverse."""
    from carttrack.data import Video

    def video(vid, n, seed):
        rng = np.random.default_rng(seed)
        pos = rng.uniform(0, 10, (n, 2))
        head = rng.uniform(-np.pi, np.pi, n)
        names = [f"{vid}L{i:06d}.jpg" for i in range(n)]
        return Video(vid, names, np.arange(n), [tmp_path / n_ for n_ in names], pos, head)

    vids = [video(v, 40, v) for v in (1, 2, 3)]

    class P(_Provider):
        def fit_split(self, reference):
            def feat(v):
                rng = np.random.default_rng(v.video_id)
                return np.column_stack([v.pos_m / 10, np.cos(v.heading_rad), np.sin(v.heading_rad)]
                                       + [rng.normal(0, 0.05, len(v)) for _ in range(3)]).astype(np.float32)
            return feat, feat, reference[:-1], reference[-1]

    monkeypatch.setattr(svrmod.ModelCache, "reference_key", lambda self, videos: "k")
    calls = {}
    real_vs, real_gs = svrmod.validation_search, svrmod.grid_search
    monkeypatch.setattr(svrmod, "validation_search",
                        lambda X, Y, Xv, Yv, cfg, rng: calls.setdefault("validation", (len(X), len(Xv)))
                        and real_vs(X, Y, Xv, Yv, cfg, rng))
    monkeypatch.setattr(svrmod, "grid_search",
                        lambda X, Y, g, cfg, rng: calls.setdefault("cv", (len(X), len(np.unique(g))))
                        and real_gs(X, Y, g, cfg, rng))
    loc = SVRLocalizer(P(), "svr-x", cache_dir=tmp_path, c_grid=[1, 10], gamma_grid=[0.5, 2], grid_samples=50).fit(vids)
    assert calls == {"validation": (80, 40)} and loc.report["select"] == "validation"
    assert loc.report["val_frames"] == 40 and loc.report["select_cpu_s"] >= 0
    calls.clear()
    again = SVRLocalizer(P(), "svr-x", cache_dir=tmp_path, c_grid=[1, 10], gamma_grid=[0.5, 2], grid_samples=50).fit(vids)
    assert calls == {} and not again.trained and again.report == loc.report  # read from the cache
    cv = SVRLocalizer(P(), "svr-x", cache_dir=tmp_path, c_grid=[1, 10], gamma_grid=[0.5, 2], grid_samples=50,
                      select="cv").fit(vids)
    assert calls == {"cv": (80, 2)} and cv.report["select"] == "cv"
    assert all(isinstance(cv.report[t]["edge"], list) for t in ("x", "y", "u", "v"))


def test_row_defaults_keep_the_grouped_cv_for_svr_triplet_only(tmp_path):
    """SVR TRIPLET keeps the old selection by default (its cached SVRs keep their keys); SVR POSENET gets
    the validation selection; an option given by the caller wins, key by key."""
    def cfg(name, **opts):
        return SVRLocalizer(_Provider(), name, cache_dir=tmp_path, **opts).cfg

    legacy = SVRConfig(**{**LEGACY_CV, "c_grid": (1.0, 10.0, 100.0)})
    assert cfg("svr-triplet") == legacy and cfg("svr-posenet") == SVRConfig()
    assert "select" not in SVRLocalizer(_Provider(), "svr-triplet", cache_dir=tmp_path).train_params()["cfg"]
    mixed = cfg("svr-triplet", select="validation")
    assert mixed.select == "validation" and mixed.c_grid == legacy.c_grid and mixed.grid_samples == 1500
    assert cfg("svr-posenet", **LEGACY_CV) == legacy
