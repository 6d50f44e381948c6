"""Long sequences (bounded stack) and the fast paths of the trackers: each fast path
against its closed form or the straightforward computation it replaces, and the
tracker points of issue 12 item 15 (re-seed weights as documented, start-independent
objective, initial heading spread)."""
from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import gtsam
import numpy as np
import pytest

from carttrack.config import ConfigError, PFConfig, load_config
from carttrack.trackers import StoreContext, make_tracker
from carttrack.trackers import factor_graph as graph_mod
from carttrack.trackers.map_prior import MapPrior
from carttrack.trackers.motion import reverse_penalty
from simulate import (calibration_pairs, make_store, simulate_measurements,
                      simulate_trajectory)
from carttrack.trackers.resampler import SystematicResampler
from carttrack.trackers.factor_graph import elimination_ordering


@pytest.fixture(scope="module")
def store():
    return make_store()


@pytest.fixture(scope="module")
def ctx(store):
    return StoreContext(store.ref_pos_m, store.ref_heading_rad,
                        calibration_pairs(store, np.random.default_rng(123), n_videos=2, n_frames=300,
                                          outlier_prob=0.05), None, 0)


@pytest.fixture(scope="module")
def seq(store):
    rng = np.random.default_rng(21)
    tr = simulate_trajectory(store, 240, rng, gaps=[(150, 8.0)])
    return tr, simulate_measurements(tr, store, rng, k=8, outlier_prob=0.15)


# --- elimination order: bounded stack ----------------------------------------------------------

def test_nested_ordering_is_a_permutation_with_log_depth_levels():
    for n in (1, 2, 7, 64, 1000):
        o = elimination_ordering(n, chain_max=0)
        keys = [o.at(j) for j in range(o.size())]
        assert sorted(keys) == list(range(n))
        level = [(k + 1 & -(k + 1)).bit_length() - 1 for k in keys]
        assert level == sorted(level) and max(level) <= math.log2(n)  # every other frame first, ...
    o = elimination_ordering(50)
    assert [o.at(j) for j in range(50)] == list(range(50))  # short chains keep frame order


def test_smoother_with_the_nested_order_equals_frame_order(ctx, seq, monkeypatch):
    """The order only changes how gtsam eliminates: the joint optimum, and the
    marginals, are the same (to solver precision) as with frame order."""
    _, meas = seq
    ref = make_tracker("smoother", ctx).track(meas)
    monkeypatch.setattr(graph_mod, "CHAIN_ORDER_MAX_FRAMES", 16)
    nested = make_tracker("smoother", ctx).track(meas)
    np.testing.assert_allclose(nested.pos_m, ref.pos_m, atol=1e-5)
    np.testing.assert_allclose(np.cos(nested.heading_rad - ref.heading_rad), 1.0, atol=1e-9)
    np.testing.assert_allclose(nested.cov, ref.cov, atol=1e-5)
    assert nested.extra["start"] == ref.extra["start"]


def test_covariances_equal_gtsam_marginals(ctx, seq):
    _, meas = seq
    tr = make_tracker("smoother", ctx)
    terms = tr.model.prepare(meas)
    pf = tr.pf.run(meas, terms)
    r = tr.smooth(meas, terms, np.column_stack([pf.pos_m, pf.heading_rad]), 2)
    m = gtsam.Marginals(r.graph, r.values)
    want = np.array([graph_mod.local_to_global_cov(m.marginalCovariance(i), r.est[i, 2])
                     for i in range(len(meas))])
    np.testing.assert_allclose(tr.covariances(r), want, atol=1e-9)


STACK_SCRIPT = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from carttrack.measurement import Measurements
    from carttrack.trackers import make_tracker
    n = int(sys.argv[1])
    t = np.arange(n) / 3.0
    pos = np.column_stack([0.3 * np.arange(n), np.zeros(n)])[:, None, :]
    meas = Measurements(tuple(map(str, range(n))), t, pos, np.zeros((n, 1)), np.ones((n, 1)),
                        np.ones((n, 1), bool), None, None, "line")
    tr = make_tracker("smoother")
    terms = tr.model.prepare(meas)
    init = np.column_stack([pos[:, 0], np.zeros(n)])
    r = tr.smooth(meas, terms, init, 1)
    cov = tr.covariances(r)
    print("ok", float(np.abs(r.est[:, 0] - pos[:, 0, 0]).max()), bool(np.isfinite(cov).all()))
""")


def test_long_chain_is_smoothed_in_a_small_stack():
    """Issue 12 item 1 in small: 12,000 frames with a 512 KiB stack. In frame order
    gtsam's recursion needs about 100 bytes per frame (90,000 frames overflow the
    default 8 MiB stack); the nested order needs log2(n) levels."""
    import resource

    def small_stack():
        resource.setrlimit(resource.RLIMIT_STACK, (512 * 1024, resource.getrlimit(resource.RLIMIT_STACK)[1]))

    out = subprocess.run([sys.executable, "-c", STACK_SCRIPT, "12000"], capture_output=True, text=True,
                         preexec_fn=small_stack, timeout=120)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    ok, err, finite = out.stdout.split()
    assert ok == "ok" and float(err) < 3.0 and finite == "True"


# --- fast paths against the computations they replace ------------------------------------------

def component_loglik(terms, i, xy, heading):
    """log(pi_in w_k p(s | c_k)) of states (P,) for frame i: (P, K), untempered (the
    straightforward formula FrameTerms.loglik replaces)."""
    if not terms.isotropic:
        return terms._cov_comp(i, xy, heading)
    dx = xy[:, 0, None] - terms.pos_m[i, None, :, 0]
    dy = xy[:, 1, None] - terms.pos_m[i, None, :, 1]
    ch = np.cos(heading)[:, None] * terms.cos_h[i] + np.sin(heading)[:, None] * terms.sin_h[i]
    e_pos = np.exp(terms.logc_pos[i] - 0.5 * terms.inv_sp2 * (dx * dx + dy * dy))
    e_h = np.exp(terms.inv_sh2 * (ch - 1.0))  # von Mises kernel: exp(-0.5 kappa * 2 (1 - cos dh))
    with np.errstate(divide="ignore"):
        return np.log(e_pos * (terms.c_vm * e_h + terms.c_unif))


def test_loglik_matches_the_mixture_formula(ctx, seq):
    """FrameTerms.loglik (one matrix product per frame) equals
    power * log(sum_k pi w_k N(s; c_k) [heading mixture] + floor), including padded
    candidates and states so far away that every term underflows."""
    _, meas = seq
    meas.valid[7, 3:] = False
    tr = make_tracker("pf", ctx)
    terms = tr.model.prepare(meas)
    rng = np.random.default_rng(0)
    for i in (0, 7, 100, len(meas) - 1):
        xy = terms.pos_m[i, 0] + rng.normal(size=(500, 2)) * np.r_[np.full(400, 1.0), np.full(100, 80.0)][:, None]
        h = rng.uniform(-np.pi, np.pi, 500)
        comp = component_loglik(terms, i, xy, h)  # log(pi_in w_k p(s | c_k)), untempered
        with np.errstate(divide="ignore"):
            want = terms.power[i] * np.log(np.exp(comp).sum(1) + np.exp(terms.logfloor[i]))
        np.testing.assert_allclose(terms.loglik(i, xy, h), want, rtol=1e-10, atol=1e-10)


def test_map_log_prob_outside_and_non_finite(store):
    mp = MapPrior.from_poses(store.ref_pos_m)
    inside = store.ref_pos_m[::50]
    ij = np.floor((inside - mp.origin_m) / mp.cell_m).astype(int)
    np.testing.assert_array_equal(mp.log_prob(inside), mp.logp[ij[:, 0], ij[:, 1]])
    odd = np.array([[1e6, 0.0], [-1e6, 3.0], [np.nan, 0.0], [np.inf, -np.inf], [0.0, 1e300]])
    np.testing.assert_array_equal(mp.log_prob(odd), np.full(5, mp.log_floor))
    assert mp.log_prob(inside[None]).shape == (1, len(inside))


def test_pf_statistics_per_block_equal_the_per_frame_ones(ctx, seq):
    """The PF's output (weighted mean, circular mean, covariance, speed) computed per
    block of frames is the same as frame by frame."""
    from carttrack.trackers.pf import _PoseStats
    rng = np.random.default_rng(4)
    n, p = 300, 50
    xs = rng.normal(size=(n, p, 4))
    xs[..., 2] = rng.uniform(-np.pi, np.pi, (n, p))
    ws = rng.random((n, p))
    out = (np.zeros((n, 2)), np.zeros(n), np.zeros((n, 3, 3)), np.zeros(n))
    st = _PoseStats(*out, p, block=64)
    for i in range(n):
        st.add(i, xs[i], ws[i])
    st.flush()
    for i in (0, 63, 64, 200, n - 1):
        w = ws[i] / ws[i].sum()
        mu = w @ xs[i, :, :2]
        h = math.atan2(w @ np.sin(xs[i, :, 2]), w @ np.cos(xs[i, :, 2]))
        r = np.column_stack([xs[i, :, :2] - mu, (xs[i, :, 2] - h + np.pi) % (2 * np.pi) - np.pi])
        np.testing.assert_allclose(out[0][i], mu, atol=1e-12)
        assert abs(out[1][i] - h) < 1e-12
        np.testing.assert_allclose(out[2][i], (r * w[:, None]).T @ r, atol=1e-12)
        assert abs(out[3][i] - w @ xs[i, :, 3]) < 1e-12


# --- issue 12 item 15 ---------------------------------------------------------------------------

def test_reseed_weighting_is_the_documented_one(ctx, seq):
    """Sensor resetting as documented in ParticleFilter._reseed: the survivors are drawn
    by their posterior weights (a far-off half of the set, which explains the frame
    more than e^8 times worse, is not drawn), and the new set's weights are the frame's
    likelihood of each particle (the sharpened update, kept because counting the
    likelihood once measured worse)."""
    _, meas = seq
    pf = make_tracker("pf", ctx)
    terms = pf.model.prepare(meas)
    rng = np.random.default_rng(2)
    P, i = 200, 30
    X = np.column_stack([terms.pos_m[i, 0] + rng.normal(size=(P, 2)) * 0.2, np.full(P, terms.heading_rad[i, 0]),
                         np.full(P, 0.5)])
    X[P // 2:, :2] += 25.0
    logw = np.full(P, -math.log(P))
    ll = pf._log_weight(terms, i, X[:, :2], X[:, 2])
    assert ll[P // 2:].max() < ll[:P // 2].min() - 8.0
    X2, w2 = pf._reseed(terms, i, X.copy(), logw, ll.copy(), 40, rng, SystematicResampler(np.random.default_rng(3)))
    from_old = (X2[:, None, :] == X[None]).all(-1)
    assert from_old.sum() == P - 40 and not from_old[:, P // 2:].any()
    lik = pf._log_weight(terms, i, X2[:, :2], X2[:, 2])
    np.testing.assert_allclose(np.log(w2) - lik, (np.log(w2) - lik)[0], atol=1e-9)
    assert abs(w2.sum() - 1.0) < 1e-12


def test_initial_heading_spread_is_its_own_setting(ctx, seq, tmp_path):
    _, meas = seq
    cfg = tmp_path / "pf.toml"
    cfg.write_text("[pf]\ninit_sigma_heading_deg = 1.0\nreseed_sigma_heading_deg = 60.0\ninit_map_frac = 0.0\n")
    ctx2 = StoreContext(ctx.ref_pos_m, ctx.ref_heading_rad, ctx.calibration, cfg, 0)
    pf = make_tracker("pf", ctx2)
    terms = pf.model.prepare(meas)
    X = pf.initiator.initial(terms, meas, np.random.default_rng(0))
    v = terms.valid[0]
    off = np.abs((X[:, 2, None] - terms.heading_rad[0, v][None] + np.pi) % (2 * np.pi) - np.pi).min(1)
    assert np.degrees(off).max() < 6.0  # 1 degree spread, not the re-seed's 60
    assert PFConfig().pf.init_sigma_heading_deg == PFConfig().pf.reseed_sigma_heading_deg  # defaults unchanged
    bad = tmp_path / "bad.toml"
    bad.write_text("[pf]\ninit_sigma_heading_deg = 0.0\n")
    with pytest.raises(ConfigError, match="init_sigma_heading_deg"):
        load_config("pf", bad)


def test_objective_is_the_same_for_every_start(ctx, seq):
    """The smoother's two starts are compared by one objective, a function of the
    trajectory alone: two starts whose first poses are 20 m apart (their graphs'
    anchoring weak priors differ) get the objective recomputed from scratch (between
    factors, backward penalty, mixture likelihood)."""
    _, meas = seq
    tr = make_tracker("smoother", ctx)
    terms = tr.model.prepare(meas)
    pf = tr.pf.run(meas, terms)
    a = np.column_stack([pf.pos_m, pf.heading_rad])
    b = a.copy()
    b[:3, 0] += 20.0
    fac = graph_mod._Factors(tr.cfg, terms, meas.t_s)
    for init in (a, b):
        r = tr.smooth(meas, terms, init, 1)
        g = gtsam.NonlinearFactorGraph()
        speeds = tr.motion.local_speeds(r.est, meas.t_s, tr.cfg.smoother.speed_window_s)  # the trajectory's own
        for i in range(1, len(meas)):
            g.add(fac.between(i, float(speeds[i])))
        v = gtsam.Values()
        for i, p in enumerate(r.est):
            v.insert(i, gtsam.Pose2(*map(float, p)))
        want = (g.error(v) + reverse_penalty(r.est, meas.t_s, tr.cfg.motion)
                - terms.path_loglik(r.est[:, :2], r.est[:, 2]).sum())
        assert abs(r.objective - want) < 1e-6 * max(1.0, abs(want))
        assert abs(tr.objective(terms, r.est, meas.t_s) - want) < 1e-6 * max(1.0, abs(want))


@pytest.mark.parametrize("gap_s", [1e9, 9e9])
@pytest.mark.parametrize("tracker", ["smoother", "fixedlag", "pf", "ukf"])
def test_a_gap_of_years_is_survived_and_the_track_resumes(tracker, gap_s):
    """A gap far beyond motion.max_gap_s (fixedlag used to fail with gtsam's
    IndeterminateSystemException at 1e9 s; the PF drifted off by tens of km at 1e10 s):
    the noise of a gap stops growing at max_gap_s, every tracker resumes on the second
    stretch within metres, and nothing is NaN."""
    from carttrack.measurement import Measurements
    n = 30
    t = np.r_[np.arange(n) / 3.0, gap_s + np.arange(n) / 3.0]
    xy = np.c_[np.r_[0.3 * np.arange(n), 0.3 * np.arange(n)], np.r_[np.zeros(n), np.ones(n)]]
    meas = Measurements(tuple(f"f{i}" for i in range(2 * n)), t, xy[:, None, :], np.zeros((2 * n, 1)),
                        np.ones((2 * n, 1)), np.ones((2 * n, 1), bool), source="test")
    traj = make_tracker(tracker, None).track(meas)
    err = np.hypot(*(traj.pos_m - xy).T)
    assert np.isfinite(traj.pos_m).all() and np.isfinite(traj.heading_rad).all()
    assert err[n + 5:].max() < 2.0, err


def test_split_dt_caps_the_gap():
    from carttrack.config import MotionConfig
    from carttrack.trackers.motion import between_sigmas, split_dt
    cfg = MotionConfig()
    assert split_dt(1e12, cfg) == (cfg.coherence_s, cfg.max_gap_s)
    assert np.allclose(between_sigmas(1e12, cfg), between_sigmas(cfg.coherence_s + cfg.max_gap_s, cfg))
    assert split_dt(30.0, cfg) == (cfg.coherence_s, 30.0 - cfg.coherence_s)  # a real gap is untouched
