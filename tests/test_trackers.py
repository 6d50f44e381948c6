"""Trackers on small seeded synthetic stores (no real data needed)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from carttrack.angles import angle_diff_rad
from carttrack.config import config_hash, load_config
from carttrack.measurement import Measurements, Trajectory
from carttrack.trackers import TRACKER_NAMES, StoreContext, make_tracker
from carttrack.trackers.map_prior import MapPrior
from carttrack.metrics import implausible_speed_fraction
from simulate import (calibration_pairs, make_store, store_context, simulate_measurements,
                      simulate_trajectory)

TRACKERS = ("pf", "smoother", "fixedlag", "ukf")


@pytest.fixture(scope="module")
def store():
    return make_store()


@pytest.fixture(scope="module")
def ctx(store):
    return store_context(store)


def pos_err(traj: Trajectory, truth) -> np.ndarray:
    return np.hypot(*(traj.pos_m - truth.pos_m).T)


def twin_offset(store, y: float) -> np.ndarray:
    """Offset to the neighbouring aisle that exists (a twin aisle 6 m away)."""
    return np.array([0.0, 6.0 if y + 6.0 <= store.aisle_y_m.max() + 1e-6 else -6.0])


@pytest.fixture(scope="module")
def noisy(store):
    rng = np.random.default_rng(1)
    tr = simulate_trajectory(store, 300, rng)
    return tr, simulate_measurements(tr, store, rng, outlier_prob=0.0)


# --- interface --------------------------------------------------------------------------------

def test_tracker_names():
    assert set(TRACKERS) | {"none"} == set(TRACKER_NAMES)
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker("tc", None)  # the temporal constraint is a search (carttrack.methods), not a tracker
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker("kalman", None)
    assert make_tracker("none").name == "none"


@pytest.mark.parametrize("name", TRACKERS)
def test_output_shape_covariance_source(name, ctx, noisy):
    tr, meas = noisy
    traj = make_tracker(name, ctx).track(meas)
    assert traj.names == meas.names and np.array_equal(traj.t_s, meas.t_s)
    assert traj.pos_m.shape == (len(meas), 2) and traj.heading_rad.shape == (len(meas),)
    assert traj.cov is not None and traj.cov.shape == (len(meas), 3, 3)
    assert np.all(np.isfinite(traj.cov))
    assert np.allclose(traj.cov, np.swapaxes(traj.cov, 1, 2))
    assert np.linalg.eigvalsh(traj.cov).min() > -1e-9
    assert np.all(traj.heading_rad >= -math.pi) and np.all(traj.heading_rad < math.pi)
    h = config_hash(load_config(name))
    assert f"{name}-{h}" in traj.source and traj.source.startswith(meas.source)


@pytest.mark.parametrize("name", TRACKERS)
def test_gaussian_noise_beats_top1(name, ctx, noisy):
    tr, meas = noisy
    top1 = pos_err(meas.best(), tr)
    err = pos_err(make_tracker(name, ctx).track(meas), tr)
    assert err.mean() < 0.85 * top1.mean(), (name, err.mean(), top1.mean())
    oe = np.abs(angle_diff_rad(make_tracker(name, ctx).track(meas).heading_rad, tr.heading_rad))
    assert np.degrees(np.median(oe)) < 6.0


@pytest.mark.parametrize("name", ("pf", "smoother", "fixedlag"))
def test_random_outliers_do_not_capture(name, store, ctx):
    rng = np.random.default_rng(2)
    tr = simulate_trajectory(store, 300, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.15)
    top1 = pos_err(meas.best(), tr)
    assert top1.max() > 5.0
    err = pos_err(make_tracker(name, ctx).track(meas), tr)
    assert err.max() < 2.0, (name, err.max())
    assert err.mean() < 0.3 * top1.mean()


@pytest.mark.parametrize("name", ("pf", "smoother", "fixedlag"))
def test_twin_aisle_aliasing(name, store, ctx):
    rng = np.random.default_rng(3)
    tr = simulate_trajectory(store, 300, rng)
    a, b = 120, 150  # 10 s in which a twin aisle 6 m away is the top match
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.0, alias=(a, b, twin_offset(store, tr.pos_m[a, 1])))
    top1 = pos_err(meas.best(), tr)
    assert top1[a:b].min() > 5.0
    err = pos_err(make_tracker(name, ctx).track(meas), tr)
    assert err[a:b].max() < 1.5, (name, err[a:b].max())
    assert err.mean() < 0.3 * top1.mean(), (name, err.mean(), top1.mean())


@pytest.mark.parametrize("name", TRACKERS)
def test_time_gaps(name, store, ctx):
    rng = np.random.default_rng(4)
    tr = simulate_trajectory(store, 300, rng, gaps=[(100, 30.0), (200, 55.0)])
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.02)
    assert np.diff(meas.t_s).max() > 50
    err = pos_err(make_tracker(name, ctx).track(meas), tr)
    assert np.median(err) < 0.4 and np.percentile(err, 95) < 1.5, (name, np.median(err), np.percentile(err, 95))


@pytest.mark.parametrize("name", ("pf", "smoother", "fixedlag", "ukf"))
def test_kidnapped_cart(name, store, ctx):
    rng = np.random.default_rng(5)
    jump = 150
    tr0 = simulate_trajectory(store, 10, np.random.default_rng(50))
    far = np.array([-tr0.pos_m[0, 0] * 0.5, store.aisle_y_m[-1] - tr0.pos_m[0, 1] + store.aisle_y_m[0]])
    tr = simulate_trajectory(store, 300, rng, gaps=[(jump, 20.0)], kidnaps={jump: far})
    assert np.hypot(*(tr.pos_m[jump] - tr.pos_m[jump - 1])) > 4.0
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.02)
    err = pos_err(make_tracker(name, ctx).track(meas), tr)
    settle = 3 if name in ("pf", "ukf") else 0  # online filters need a few frames, smoothers none
    if name == "ukf":
        settle = 30  # the unimodal filter only recovers through its reset
    assert np.percentile(err[jump + settle:], 90) < 1.0, (name, err[jump:jump + 10])
    assert np.median(err[:jump]) < 0.4


def test_fixedlag_batch_matches_incremental(store, noisy, tmp_path):
    tr, meas = noisy
    p = tmp_path / "batch.toml"
    p.write_text('[fixedlag]\nmethod = "batch"\n')
    base = StoreContext(store.ref_pos_m, store.ref_heading_rad, [], None, 0)
    inc = make_tracker("fixedlag", base).track(meas)
    bat = make_tracker("fixedlag", StoreContext(store.ref_pos_m, store.ref_heading_rad, [], p, 0)).track(meas)
    assert np.abs(inc.pos_m - bat.pos_m).max() < 0.05
    assert np.linalg.eigvalsh(bat.cov).min() > 0 and bat.extra["lag_s"] == 5.0


def test_smoother_marginals_shrink_with_measurements(store, ctx, noisy):
    tr, meas = noisy
    traj = make_tracker("smoother", ctx).track(meas)
    sd = np.sqrt(traj.cov[:, 0, 0])
    assert np.median(sd) < 0.3
    # dropping the measurements of a stretch leaves the chain there less certain
    v = meas.valid.copy()
    pos = meas.pos_m.copy()
    # far off the map and scattered (consistently shifted candidates would be a kidnap, and followed)
    pos[100:130] = np.random.default_rng(0).uniform(40.0, 80.0, pos[100:130].shape)
    m2 = Measurements(meas.names, meas.t_s, pos, meas.heading_rad, meas.score, v, None, None, meas.source)
    t2 = make_tracker("smoother", ctx).track(m2)
    assert np.trace(t2.cov[115, :2, :2]) > 2 * np.trace(traj.cov[115, :2, :2])


def test_max_mixture_marginals_keep_the_measurements(store, ctx, noisy, tmp_path):
    """Max-mixture stops when the association repeats; its covariances must still be the
    marginals of the graph its estimate optimises (with the unaries), not of the motion
    factors alone (there every frame's std grows with its distance from the anchor at frame
    0: tens of metres, and on EgoCart video 6 a singular system)."""
    tr, meas = noisy
    cfg = tmp_path / "smoother.toml"
    cfg.write_text('[smoother]\nassociation = "max-mixture"\n')
    c = StoreContext(ctx.ref_pos_m, ctx.ref_heading_rad, ctx.calibration, cfg, ctx.seed)
    traj = make_tracker("smoother", c).track(meas)
    assert traj.extra["rounds"] < load_config("smoother", cfg).smoother.iterations  # it converged
    assert np.median(pos_err(traj, tr)) < 0.4
    sd = np.sqrt(traj.cov[:, 0, 0])
    assert np.median(sd) < 0.3 and sd.max() < 1.0


# --- determinism ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", TRACKERS)
def test_deterministic_for_a_seed(name, ctx, noisy):
    _, meas = noisy
    a = make_tracker(name, ctx).track(meas)
    tracker = make_tracker(name, ctx)
    b = tracker.track(meas)
    c = tracker.track(meas)  # the same tracker twice
    for t in (b, c):
        assert np.array_equal(a.pos_m, t.pos_m) and np.array_equal(a.heading_rad, t.heading_rad)
        assert np.array_equal(a.cov, t.cov)


def test_seed_changes_particles(store, ctx, noisy):
    _, meas = noisy
    ctx1 = StoreContext(ctx.ref_pos_m, ctx.ref_heading_rad, ctx.calibration, None, 1)
    a = make_tracker("pf", ctx).track(meas)
    b = make_tracker("pf", ctx1).track(meas)
    assert not np.array_equal(a.pos_m, b.pos_m)
    assert np.abs(a.pos_m - b.pos_m).mean() < 0.2


def test_global_numpy_rng_untouched(ctx, noisy):
    _, meas = noisy
    np.random.seed(7)
    expect = np.random.random(3)
    np.random.seed(7)
    make_tracker("pf", ctx).track(meas)
    assert np.array_equal(np.random.random(3), expect)


# --- closed-form checks -----------------------------------------------------------------------

def exact_cov_measurements(tr, sigma=1e-4):
    n = len(tr.t_s)
    cov = np.tile(np.diag([sigma ** 2, sigma ** 2, sigma ** 2]), (n, 1, 1, 1))
    return Measurements(tuple(tr.names), tr.t_s.copy(), tr.pos_m[:, None].copy(), tr.heading_rad[:, None].copy(),
                        np.ones((n, 1)), np.ones((n, 1), bool), cov, None, "exact")


def test_ukf_recovers_exact_measurements(store):
    tr = simulate_trajectory(store, 150, np.random.default_rng(6))
    traj = make_tracker("ukf", None).track(exact_cov_measurements(tr))
    assert np.abs(traj.pos_m - tr.pos_m).max() < 1e-3
    assert np.abs(angle_diff_rad(traj.heading_rad, tr.heading_rad)).max() < 1e-3
    assert traj.cov[1:, 0, 0].max() < 1e-6  # frame 0 keeps the initial uncertainty


@pytest.mark.parametrize("name", ("pf", "smoother", "fixedlag"))
def test_exact_measurements_are_followed(name, store):
    """Exact poses (covariance floored to measurement.min_sigma_*): close to them everywhere."""
    tr = simulate_trajectory(store, 150, np.random.default_rng(6))
    traj = make_tracker(name, StoreContext(store.ref_pos_m, store.ref_heading_rad)).track(exact_cov_measurements(tr))
    assert np.percentile(np.abs(traj.pos_m - tr.pos_m), 95) < 0.1
    assert np.degrees(np.median(np.abs(angle_diff_rad(traj.heading_rad, tr.heading_rad)))) < 1.0


def test_ukf_gate_ignores_a_far_candidate(store, ctx):
    rng = np.random.default_rng(8)
    tr = simulate_trajectory(store, 120, rng)
    meas = simulate_measurements(tr, store, rng, k=1, outlier_prob=0.0)
    pos = meas.pos_m.copy()
    pos[60, 0] += np.array([0.0, 8.0])
    m2 = Measurements(meas.names, meas.t_s, pos, meas.heading_rad, meas.score, meas.valid, None, None, "x")
    traj = make_tracker("ukf", ctx).track(m2)
    assert traj.extra["candidate"][60] == -1
    assert pos_err(traj, tr)[60] < 1.0


def test_ukf_picks_nearest_candidate_in_gate(store, ctx):
    rng = np.random.default_rng(9)
    tr = simulate_trajectory(store, 120, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.0, alias=(50, 60, twin_offset(store, 0.0)))
    traj = make_tracker("ukf", ctx).track(meas)
    assert np.all(traj.extra["candidate"][50:60] >= 1)  # the twin (rank 0) is outside the gate
    assert pos_err(traj, tr)[50:60].max() < 1.0


def test_ukf_resets_only_on_a_confident_frame(store, ctx, tmp_path):
    """On 30 frames the candidates are random reference poses with low scores (a failing
    retrieval): the UKF coasts through them instead of re-initialising at a top-1 that is
    a guess (ukf.reset_min_inlier_prob; 0 = the earlier rule, reset on any frame)."""
    rng = np.random.default_rng(12)
    tr = simulate_trajectory(store, 200, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.0)
    pos, head, score = meas.pos_m.copy(), meas.heading_rad.copy(), meas.score.copy()
    j = rng.integers(0, len(store.ref_pos_m), (30, meas.k))
    pos[120:150], head[120:150] = store.ref_pos_m[j], store.ref_heading_rad[j]
    score[120:150] = np.sort(0.80 + 0.01 * rng.standard_normal((30, meas.k)), axis=1)[:, ::-1]
    m2 = Measurements(meas.names, meas.t_s, pos, head, score, meas.valid, None, None, "x")
    old = tmp_path / "ukf.toml"
    old.write_text("[ukf]\nreset_min_inlier_prob = 0.0\n")
    e_new = pos_err(make_tracker("ukf", ctx).track(m2), tr)[120:150]
    e_old = pos_err(make_tracker("ukf", StoreContext(ctx.ref_pos_m, ctx.ref_heading_rad, ctx.calibration, old, 0))
                    .track(m2), tr)[120:150]
    assert e_old.max() > 5.0, e_old.max()  # reset at a random reference
    assert e_new.mean() < 0.5 * e_old.mean(), (e_new.mean(), e_old.mean())


# --- measurement models ----------------------------------------------------------------------

def test_calibration_recovers_scales(store):
    rng = np.random.default_rng(10)
    pairs = calibration_pairs(store, rng, n_videos=3, n_frames=300, k=1, sigma_pos_m=0.3,
                              sigma_heading_rad=math.radians(5), outlier_prob=0.1)
    ctx = StoreContext(store.ref_pos_m, store.ref_heading_rad, pairs, None, 0)
    m = make_tracker("pf", ctx).model
    assert m.calibrated and m.info["calibrated"]
    assert 0.2 < m.sigma_pos_m < 0.4
    assert 3 < math.degrees(m.sigma_heading_rad) < 8
    # inlier frames score ~0.92, outlier frames ~0.85: the logistic must separate them
    pin = lambda s: 1 / (1 + math.exp(-(m.inlier_logit + m.inlier_logit_slope * (s - 0.9))))  # noqa: E731
    assert pin(0.92) > 0.8 and pin(0.85) < 0.5


def test_no_calibration_uses_config_defaults(store):
    ctx = StoreContext(store.ref_pos_m, store.ref_heading_rad, [], None, 0)
    m = make_tracker("pf", ctx).model
    cfg = load_config("pf").measurement
    assert not m.calibrated
    assert m.sigma_pos_m == cfg.sigma_pos_m and m.temperature == cfg.temperature
    assert math.isclose(math.degrees(m.sigma_heading_rad), cfg.sigma_heading_deg)


def test_mixture_floor_bounds_a_wrong_match(ctx, noisy):
    tr, meas = noisy
    terms = make_tracker("pf", ctx).model.prepare(meas)
    xy = tr.pos_m[:1]
    h = tr.heading_rad[:1]
    good = terms.loglik(0, xy, h)[0]
    far = terms.loglik(0, xy + 30.0, h)[0]
    assert good > far
    assert far == pytest.approx(terms.power[0] * terms.logfloor[0], abs=1e-6)


@pytest.mark.parametrize("name", ("pf", "smoother", "ukf"))
def test_single_pose_with_covariance(name, store):
    """External predictions: one pose per frame with covariance, no calibration data."""
    rng = np.random.default_rng(11)
    tr = simulate_trajectory(store, 200, rng)
    meas = simulate_measurements(tr, store, rng, with_cov=True, outlier_prob=0.05)
    ctx = StoreContext(store.ref_pos_m, store.ref_heading_rad, [], None, 0)
    top1 = pos_err(meas.best(), tr)
    err = pos_err(make_tracker(name, ctx).track(meas), tr)
    if name != "ukf":
        assert err.max() < 2.0
    assert np.median(err) < np.median(top1)


@pytest.mark.parametrize("name", TRACKERS)
def test_no_context_and_one_frame(name, store):
    tr = simulate_trajectory(store, 1, np.random.default_rng(12))
    meas = simulate_measurements(tr, store, np.random.default_rng(12), outlier_prob=0.0)
    traj = make_tracker(name, None).track(meas)
    assert len(traj) == 1 and pos_err(traj, tr)[0] < 1.0


# --- map prior --------------------------------------------------------------------------------

def test_map_prior(store):
    mp = MapPrior.from_poses(store.ref_pos_m)
    on = mp.log_prob(store.ref_pos_m[::50])
    assert np.all(on > -0.05)
    assert mp.log_prob(np.array([[0.0, 3.0]]))[0] == pytest.approx(mp.log_floor)  # between two aisles
    assert mp.log_prob(np.array([[500.0, 500.0]]))[0] == mp.log_floor
    assert mp.log_prob(np.array([[0.0, 0.4]]))[0] > math.log(0.5)  # within the 0.5 m dilation
    s = mp.sample(200, np.random.default_rng(0))
    assert np.all(mp.log_prob(s) > math.log(0.5))
    flat = MapPrior.flat()
    assert np.all(flat.log_prob(np.array([[1e3, -1e3]])) == 0.0)


# --- plausibility -----------------------------------------------------------------------------

def test_trackers_are_plausible_where_top1_is_not(store, ctx):
    rng = np.random.default_rng(13)
    tr = simulate_trajectory(store, 300, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.1)
    assert implausible_speed_fraction(meas.best()) > 0.1
    assert implausible_speed_fraction(make_tracker("smoother", ctx).track(meas)) < 0.02


# --- causality ---------------------------------------------------------------------------------

def _prefix(meas: Measurements, m: int) -> Measurements:
    """The first m frames of a sequence (and of its odometry)."""
    import dataclasses
    od = meas.odometry
    if od is not None:
        od = dataclasses.replace(od, dtheta_rad=od.dtheta_rad[:m].copy(), sigma_theta_rad=od.sigma_theta_rad[:m].copy(),
                                 dpos_m=od.dpos_m[:m].copy(), sigma_xy_m=od.sigma_xy_m[:m].copy(),
                                 dir_rad=od.dir_rad[:m].copy(), sigma_dir_rad=od.sigma_dir_rad[:m].copy())
    out = Measurements(meas.names[:m], meas.t_s[:m].copy(), meas.pos_m[:m].copy(), meas.heading_rad[:m].copy(),
                       meas.score[:m].copy(), meas.valid[:m].copy(), None if meas.cov is None else meas.cov[:m].copy(),
                       None if meas.ref_index is None else meas.ref_index[:m].copy(), meas.source)
    return out if od is None else dataclasses.replace(out, odometry=od)


def _altered_future(meas: Measurements, m: int, rng) -> Measurements:
    """The same sequence with every frame from m on replaced by candidates 30 m away."""
    pos = meas.pos_m.copy()
    pos[m:] += np.array([30.0, -20.0]) + rng.normal(size=pos[m:].shape)
    head = meas.heading_rad.copy()
    head[m:] = rng.uniform(-np.pi, np.pi, head[m:].shape)
    return Measurements(meas.names, meas.t_s.copy(), pos, head, meas.score.copy(), meas.valid.copy(),
                        None, None, meas.source)


def test_pf_output_at_t_depends_on_no_later_frame(store, ctx):
    """The particle filter is causal: its estimate of frame t is the same whether the
    frames after t are there, absent, or entirely different."""
    rng = np.random.default_rng(21)
    tr = simulate_trajectory(store, 160, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.1)
    m = 90
    pf = make_tracker("pf", ctx)
    full, cut, alt = pf.track(meas), pf.track(_prefix(meas, m)), pf.track(_altered_future(meas, m, rng))
    np.testing.assert_array_equal(full.pos_m[:m], cut.pos_m)
    np.testing.assert_array_equal(full.heading_rad[:m], cut.heading_rad)
    np.testing.assert_array_equal(full.pos_m[:m], alt.pos_m[:m])
    assert np.abs(full.pos_m[m:] - alt.pos_m[m:]).max() > 5.0  # the altered frames do reach the filter


def _with_odometry(meas: Measurements, od, m: int | None = None, rng=None) -> Measurements:
    """``meas`` carrying the odometry ``od``; with ``m``: its steps from m on (which need
    frames from m on) replaced by gross ones: 1 rad each, random directions."""
    import dataclasses
    if m is not None:
        dth, dr = od.dtheta_rad.copy(), od.dir_rad.copy()
        dth[m:] = 1.0  # a turn-rate jump (a median over the steps around m-1 would move)
        dr[m:] = np.where(np.isfinite(dr[m:]), rng.uniform(-np.pi, np.pi, len(meas) - m), np.nan)
        od = dataclasses.replace(od, dtheta_rad=dth, dir_rad=dr)
    return dataclasses.replace(meas, odometry=od)


def test_pf_with_odometry_depends_on_no_later_frame(store, ctx):
    """Causal with odometry too: the odometry steps from frame m on (the steps into the
    frames from m on) cannot change the filter's estimate of any frame before m, whatever
    the motion model does with odometry (e.g. comparing a step with its neighbours)."""
    from simulate import simulate_odometry
    rng = np.random.default_rng(23)
    tr = simulate_trajectory(store, 160, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.1)
    od, _ = simulate_odometry(tr, rng)
    m = 90
    pf = make_tracker("pf", ctx)
    full = pf.track(_with_odometry(meas, od))
    cut = pf.track(_prefix(_with_odometry(meas, od), m))
    alt = pf.track(_with_odometry(meas, od, m, rng))
    np.testing.assert_array_equal(full.pos_m[:m], cut.pos_m)
    np.testing.assert_array_equal(full.heading_rad[:m], cut.heading_rad)
    np.testing.assert_array_equal(full.pos_m[:m], alt.pos_m[:m])
    np.testing.assert_array_equal(full.heading_rad[:m], alt.heading_rad[:m])
    assert np.abs(angle_diff_rad(full.heading_rad[m:], alt.heading_rad[m:])).max() > 0.1  # the altered steps count


def test_fixedlag_output_at_t_depends_on_no_frame_beyond_t_plus_lag(store, ctx):
    """The fixed-lag smoother's output for frame t uses frames up to t + lag_s only:
    replacing every frame after T changes nothing at frames with t <= T - lag_s, and
    does change frames within the lag."""
    rng = np.random.default_rng(22)
    tr = simulate_trajectory(store, 160, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.1)
    m = 100
    fl = make_tracker("fixedlag", ctx)
    lag = fl.cfg.fixedlag.lag_s
    full, alt = fl.track(meas), fl.track(_altered_future(meas, m, rng))
    safe = meas.t_s < meas.t_s[m] - lag  # frames whose window ends before frame m
    assert safe.sum() > 50
    np.testing.assert_allclose(full.pos_m[safe], alt.pos_m[safe], atol=1e-9)
    np.testing.assert_allclose(np.cos(full.heading_rad[safe] - alt.heading_rad[safe]), 1.0, atol=1e-12)
    near = (meas.t_s >= meas.t_s[m] - lag) & (np.arange(len(meas)) < m)
    assert np.abs(full.pos_m[near] - alt.pos_m[near]).max() > 1e-6  # within the lag the future does count


# --- injected parts -------------------------------------------------------------------------------

def test_systematic_resampler_is_filterpys_with_an_explicit_generator():
    """The resampler gives filterpy's systematic_resample indexes for the same offset,
    draws the offset from its own generator and leaves numpy's global RNG alone; the
    legacy stream equals np.random.seed + np.random.random (the earlier global-RNG draws)."""
    from filterpy.monte_carlo import systematic_resample

    from carttrack.trackers.resampler import SystematicResampler, legacy_stream
    rng = np.random.default_rng(0)
    for n in (1, 7, 300):
        w = rng.random(n) ** 4
        w /= w.sum()
        np.random.seed(42)
        want = systematic_resample(w)
        state = np.random.get_state()
        got = SystematicResampler(legacy_stream(42))(w)
        np.testing.assert_array_equal(got, want)
        assert all(np.array_equal(a, b) for a, b in zip(np.random.get_state(), state) if isinstance(a, np.ndarray))
    np.random.seed(7)
    want = [np.random.random() for _ in range(3)]
    g = legacy_stream(7)
    assert [g.random() for _ in range(3)] == want


def test_trackers_are_compositions_of_one_motion_model(ctx):
    from carttrack.trackers.motion import CartMotionModel
    for name in ("pf", "smoother", "fixedlag", "ukf"):
        t = make_tracker(name, ctx)
        assert isinstance(t.motion, CartMotionModel) and t.motion.cfg == t.cfg.motion
    sm = make_tracker("smoother", ctx)
    assert sm.start.pf.motion.cfg == sm.cfg.motion and sm.pf is sm.start.pf
