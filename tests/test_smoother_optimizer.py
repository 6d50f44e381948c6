"""The batch smoother's optimizer (``smoother.optimizer``): gtsam's Levenberg-Marquardt
(default) or dogleg, both reaching the same solution on a small synthetic store."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from carttrack.config import ConfigError, load_config
from carttrack.trackers import StoreContext, make_tracker
from carttrack.trackers.factor_graph import elimination_ordering, optimizer_params
from simulate import make_store, simulate_measurements, simulate_trajectory, store_context


@pytest.fixture(scope="module")
def case():
    store = make_store()
    rng = np.random.default_rng(1)
    tr = simulate_trajectory(store, 300, rng)
    return store, store_context(store), tr, simulate_measurements(tr, store, rng, outlier_prob=0.1)


def _ctx(ctx, tmp_path, text):
    p = tmp_path / "smoother.toml"
    p.write_text(text)
    return StoreContext(ctx.ref_pos_m, ctx.ref_heading_rad, ctx.calibration, p, ctx.seed)


def test_default_is_lm_and_dogleg_is_accepted_and_others_are_not(tmp_path):
    sc = load_config("smoother").smoother
    assert sc.optimizer == "lm" and sc.optimizer_relative_tol == 1e-4
    p = tmp_path / "smoother.toml"
    p.write_text('[smoother]\noptimizer = "dogleg"\n')
    assert load_config("smoother", p).smoother.optimizer == "dogleg"
    p.write_text('[smoother]\noptimizer = "gauss-newton"\n')
    with pytest.raises(ConfigError, match="optimizer"):
        load_config("smoother", p)


def test_optimizer_params_follow_the_config(tmp_path):
    p = tmp_path / "smoother.toml"
    p.write_text('[smoother]\nmax_lm_iterations = 7\noptimizer = "dogleg"\noptimizer_relative_tol = 1e-3\n')
    sc = load_config("smoother", p).smoother
    cls, params = optimizer_params(sc, elimination_ordering(5))
    assert cls is gtsam.DoglegOptimizer and isinstance(params, gtsam.DoglegParams)
    assert params.getMaxIterations() == 7 and params.getRelativeErrorTol() == 1e-3
    p.write_text('[smoother]\nmax_lm_iterations = 7\noptimizer = "lm"\noptimizer_relative_tol = 1e-4\n')
    cls, params = optimizer_params(load_config("smoother", p).smoother, elimination_ordering(5))
    assert cls is gtsam.LevenbergMarquardtOptimizer and isinstance(params, gtsam.LevenbergMarquardtParams)
    assert params.getMaxIterations() == 7 and params.getAbsoluteErrorTol() == 1e-4
    assert params.getRelativeErrorTol() == 1e-4
    for bad in ("0", "1", "-0.1"):
        p.write_text(f"[smoother]\noptimizer_relative_tol = {bad}\n")
        with pytest.raises(ConfigError, match="optimizer_relative_tol"):
            load_config("smoother", p)


def test_dogleg_and_lm_reach_the_same_track(case, tmp_path):
    store, ctx, tr, meas = case
    dl = make_tracker("smoother", _ctx(ctx, tmp_path, '[smoother]\noptimizer = "dogleg"\n'
                                                       'optimizer_relative_tol = 1e-3\n')).track(meas)
    lm = make_tracker("smoother", ctx).track(meas)
    # the option is used: the two optimizers take other paths ...
    assert not np.array_equal(dl.pos_m, lm.pos_m)
    # ... to the same solution, and both track
    assert np.median(np.hypot(*(dl.pos_m - lm.pos_m).T)) < 1e-3
    top1 = np.hypot(*(meas.best().pos_m - tr.pos_m).T).mean()
    for t in (dl, lm):
        assert np.hypot(*(t.pos_m - tr.pos_m).T).mean() < 0.85 * top1
    assert abs(dl.extra["objective"] - lm.extra["objective"]) < 0.01
