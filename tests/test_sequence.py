"""The candidate-sequence (Viterbi) start, the backward-motion penalty, the smoother's
multi-start selection and the inlier-probability bound."""
from __future__ import annotations

import math

import numpy as np
import pytest

from carttrack.config import ConfigError, MotionConfig, load_config
from carttrack.measurement import Measurements
from carttrack.trackers import StoreContext, make_tracker
from carttrack.trackers.measurement_models import MeasurementModel
from carttrack.trackers.motion import between_sigmas, reverse_penalty
from carttrack.trackers.sequence import candidate_sequence, sequence_poses
from simulate import (calibration_pairs, make_store, simulate_measurements,
                      simulate_trajectory)


def straight_track(n=60, speed=0.6, fps=3.0):
    t = np.arange(n) / fps
    pos = np.column_stack([speed * t, np.zeros(n)])
    return t, pos, np.zeros(n)


def meas_from(t, cands_pos, cands_head, scores):
    n, k = scores.shape
    return Measurements(tuple(f"f{i}" for i in range(n)), t, cands_pos, cands_head, scores,
                        np.ones((n, k), bool), None, None, "test")


def model(**kw):
    return MeasurementModel(**{"sigma_pos_m": 0.2, "sigma_heading_rad": math.radians(5), "inlier_logit": 2.0,
                               "power": 1.0, **kw})


def test_sequence_follows_the_odometry_heading():
    """A cart turning on the spot by 25 deg per frame; each frame has the true pose and
    the same place facing the first frame's heading (no turn), each ranked first on
    about half the frames. Blind, the random-walk heading prefers not turning; with the
    measured heading change the path takes the turning candidates."""
    from carttrack.odometry import Odometry
    rng = np.random.default_rng(1)
    n = 40
    t = np.arange(n) / 3.0
    head = np.radians(25.0) * np.arange(n)
    cp = np.zeros((n, 2, 2))
    ch = np.zeros((n, 2))
    truth_rank = (rng.random(n) < 0.5).astype(int)
    for i in range(n):
        r = truth_rank[i]
        ch[i, r], ch[i, 1 - r] = head[i], 0.0
    meas = meas_from(t, cp, ch, np.tile([0.93, 0.92], (n, 1)))
    terms = model(sigma_heading_rad=math.radians(10)).prepare(meas)
    od = Odometry.empty(n)
    dth = np.r_[np.nan, np.full(n - 1, np.radians(25.0))]
    od = Odometry(dth, np.where(np.isnan(dth), np.nan, np.radians(0.5)), od.dpos_m, od.sigma_xy_m, od.dir_rad,
                  od.sigma_dir_rad)
    args = (terms, t, MotionConfig(), 0.05, -math.log(600 * 2 * math.pi))
    blind = candidate_sequence(*args)
    with_odo = candidate_sequence(*args, odometry=od)
    assert (with_odo == truth_rank).mean() > 0.9
    assert (blind == truth_rank).mean() < 0.75


def test_sequence_prefers_a_consistent_run_over_confident_jumps():
    """Frame by frame the top candidate alternates between the track and random far
    places (higher score); the Viterbi path keeps the consistent track."""
    rng = np.random.default_rng(0)
    t, pos, head = straight_track()
    n = len(t)
    cp = np.zeros((n, 2, 2))
    ch = np.zeros((n, 2))
    truth_rank = np.zeros(n, int)
    for i in range(n):
        far = np.array([rng.uniform(-30, 30), rng.uniform(10, 30)])
        r = int(rng.random() < 0.4)  # the truth is rank 1 on 40 % of frames
        truth_rank[i] = r
        cp[i, r] = pos[i] + 0.05 * rng.standard_normal(2)
        cp[i, 1 - r] = far
        ch[i, r] = head[i]
        ch[i, 1 - r] = rng.uniform(-math.pi, math.pi)
    sc = np.tile([0.93, 0.92], (n, 1))
    meas = meas_from(t, cp, ch, sc)
    terms = model().prepare(meas)
    chosen = candidate_sequence(terms, t, MotionConfig(), 0.05, -math.log(600 * 2 * math.pi))
    assert (chosen == truth_rank).mean() > 0.95
    # the plain top-1 would be right only where the truth is rank 0
    assert (truth_rank == 0).mean() < 0.8


def test_sequence_skips_an_all_wrong_frame_and_interpolates():
    t, pos, head = straight_track(30)
    n = len(t)
    cp = pos[:, None, :].copy()
    ch = head[:, None].copy()
    cp[15, 0] = [50.0, 50.0]  # the only candidate of frame 15 is far away
    meas = meas_from(t, cp, ch, np.full((n, 1), 0.9))
    terms = model().prepare(meas)
    chosen = candidate_sequence(terms, t, MotionConfig(), 0.05, -math.log(600 * 2 * math.pi))
    assert chosen[15] == -1 and (np.delete(chosen, 15) == 0).all()
    poses = sequence_poses(terms, chosen, t)
    np.testing.assert_allclose(poses[15, :2], 0.5 * (pos[14] + pos[16]), atol=1e-9)


def test_sequence_never_picks_an_invalid_candidate():
    t, pos, head = straight_track(20)
    cp = np.stack([pos + [0.0, 8.0], pos], axis=1)  # rank 0 a far twin, rank 1 the track ...
    ch = np.stack([head, head], axis=1)
    valid = np.ones((20, 2), bool)
    valid[:, 1] = False  # ... but rank 1 is invalid (padding)
    meas = Measurements(tuple(f"f{i}" for i in range(20)), t, cp, ch, np.tile([0.9, 0.8], (20, 1)), valid,
                        None, None, "test")
    chosen = candidate_sequence(model().prepare(meas), t, MotionConfig(), 0.05, -8.0)
    assert set(chosen.tolist()) <= {0, -1}


def test_reverse_penalty_closed_form():
    cfg = MotionConfig()
    t = np.array([0.0, 1.0])
    fwd = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    assert reverse_penalty(fwd, t, cfg) == 0.0
    back = np.array([[0.0, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    s_f = between_sigmas(1.0, cfg)[0]
    s_b = math.hypot(cfg.jitter_sigma_m, 0.5 * cfg.reverse_max_mps * 1.0)
    assert reverse_penalty(back, t, cfg) == pytest.approx(0.5 * 0.25 * (1 / s_b ** 2 - 1 / s_f ** 2))
    # heading pi: the same displacement is now forward
    turned = back.copy()
    turned[:, 2] = math.pi
    assert reverse_penalty(turned, t, cfg) == 0.0


def test_path_loglik_matches_per_frame_loglik():
    store = make_store()
    rng = np.random.default_rng(3)
    tr = simulate_trajectory(store, 40, rng)
    for with_cov in (False, True):
        meas = simulate_measurements(tr, store, rng, outlier_prob=0.2, with_cov=with_cov)
        terms = model().prepare(meas)
        xy = tr.pos_m + 0.1
        h = tr.heading_rad + 0.05
        one = np.array([terms.loglik(i, xy[i:i + 1], h[i:i + 1])[0] for i in range(len(tr.t_s))])
        np.testing.assert_allclose(terms.path_loglik(xy, h), one, rtol=1e-9, atol=1e-9)


def test_min_inlier_prob_bounds_the_logistic():
    t, pos, head = straight_track(10)
    meas = meas_from(t, pos[:, None, :], head[:, None], np.full((10, 1), 0.5))  # far below the score centre
    _, lout = model(inlier_logit=0.0, inlier_logit_slope=100.0, min_inlier_prob=0.0).log_weights(meas)
    assert np.exp(lout).min() > 0.999  # unbounded: the frame is dismissed as an outlier
    logw, lout = MeasurementModel(inlier_logit=0.0, inlier_logit_slope=100.0, min_inlier_prob=0.1).log_weights(meas)
    np.testing.assert_allclose(np.exp(logw[:, 0]), 0.1, rtol=1e-9)
    np.testing.assert_allclose(np.exp(lout), 0.9, rtol=1e-9)


def test_min_inlier_prob_is_validated(tmp_path):
    p = tmp_path / "pf.toml"
    p.write_text("[measurement]\nmin_inlier_prob = 1.0\n")
    with pytest.raises(ConfigError, match="min_inlier_prob"):
        load_config("pf", p)


def test_smoother_keeps_the_start_with_the_lower_objective(tmp_path):
    """A cart kidnapped far away: the smoother records both starts' objectives and
    returns the lower one; with sequence_start off only the PF start is tried."""
    store = make_store()
    rng = np.random.default_rng(5)
    ctx = StoreContext(store.ref_pos_m, store.ref_heading_rad,
                       calibration_pairs(store, np.random.default_rng(123), n_videos=2, n_frames=300,
                                         outlier_prob=0.05), None, 0)
    tr = simulate_trajectory(store, 200, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.1)
    out = make_tracker("smoother", ctx).track(meas)
    obj = out.extra["objectives"]
    assert set(obj) == {"pf", "sequence"}
    assert out.extra["start"] == min(obj, key=obj.get)
    assert np.median(np.hypot(*(out.pos_m - tr.pos_m).T)) < 0.4
    cfg = tmp_path / "smoother.toml"
    cfg.write_text("[smoother]\nsequence_start = false\n")
    ctx.config_path = cfg
    only = make_tracker("smoother", ctx).track(meas)
    assert set(only.extra["objectives"]) == {"pf"} and only.extra["start"] == "pf"


@pytest.mark.parametrize("body, key", [("sequence_select_rounds = 7", "sequence_select_rounds"),
                                       ("sequence_select_rounds = 0", "sequence_select_rounds"),
                                       ("sequence_break_prob = 0.0", "sequence_break_prob"),
                                       ("sequence_drop_margin = -1.0", "sequence_drop_margin")])
def test_sequence_settings_are_validated(tmp_path, body, key):
    p = tmp_path / "smoother.toml"
    p.write_text(f"[smoother]\n{body}\n")
    with pytest.raises(ConfigError, match=key):
        load_config("smoother", p)


@pytest.mark.parametrize("association", ["em", "max-mixture"])
def test_smoother_recovers_from_a_lost_pf_start(tmp_path, association):
    """A cart kidnapped across the store in a 20 s gap: whatever the PF start does, the
    smoothed track after the jump is right (the sequence start knows no inertia)."""
    ctx, meas, tr = _kidnap_case()
    assert np.hypot(*(tr.pos_m[120] - tr.pos_m[119])) > 4.0
    cfg = tmp_path / "smoother.toml"
    cfg.write_text(f'[smoother]\nassociation = "{association}"\n')
    ctx.config_path = cfg
    out = make_tracker("smoother", ctx).track(meas)
    err = np.hypot(*(out.pos_m - tr.pos_m).T)
    assert np.median(err) < 0.4 and np.percentile(err[120:], 90) < 1.0, (association, out.extra["start"])


def test_sequence_transitions_do_not_depend_on_the_block_or_a_reused_buffer(monkeypatch):
    """The Viterbi's transitions are written block by block into one reused buffer
    (:func:`carttrack.trackers.sequence._transitions` with ``out``): a buffer full of
    NaN gives the same array as a fresh one (every entry written, -inf where a frame has
    no predecessor that far back), and small blocks give the same path as one block, with
    and without odometry (partly missing) and with a gap in time."""
    from carttrack.odometry import Odometry
    from carttrack.trackers import sequence as seq
    rng = np.random.default_rng(3)
    n, k = 90, 4
    t = np.arange(n) / 3.0
    t[50:] += 20.0  # a gap
    cp = rng.normal(0, 2.0, (n, k, 2)) + (0.3 * np.arange(n))[:, None, None]
    ch = rng.uniform(-np.pi, np.pi, (n, k))
    meas = meas_from(t, cp, ch, np.sort(rng.uniform(0.8, 0.95, (n, k)), axis=1)[:, ::-1])
    terms = model().prepare(meas)
    dth = np.r_[np.nan, rng.normal(0, 0.1, n - 1)]
    dth[rng.random(n) < 0.2] = np.nan
    e = Odometry.empty(n)
    od = Odometry(dth, np.where(np.isnan(dth), np.nan, 0.05), e.dpos_m, e.sigma_xy_m, e.dir_rad, e.sigma_dir_rad)
    args = (terms, t, MotionConfig(), 0.05, -math.log(600 * 2 * math.pi))
    for kw in ({}, {"odometry": od}):
        whole = candidate_sequence(*args, **kw)
        with monkeypatch.context() as m:
            m.setattr(seq, "BLOCK", 7)
            assert np.array_equal(candidate_sequence(*args, **kw), whole)
    # the buffer path against a fresh array, for the first block (rows without predecessors) and a later one
    mvar = np.full((n, 1), 1.0 / terms.inv_sp2), np.full((n, 1), 1.0 / terms.inv_sh2)
    c_out = np.concatenate([[0.0], np.cumsum(terms.logfloor * terms.power)])
    for b0, b1 in ((1, 30), (30, 61)):
        targs = (terms, t, b0, b1, 10, MotionConfig(), 0.0, *mvar, c_out, math.log1p(-0.05), -9.0)
        fresh = seq._transitions(*targs)
        buf = np.full((10, 40, k, k), np.nan)
        got = seq._transitions(*targs, out=buf)
        assert got.shape == (10, b1 - b0, k, k) and not np.isnan(got).any()
        assert np.array_equal(got, fresh)
        if b0 == 1:
            assert np.isneginf(got[9, :9]).all() and np.isfinite(got[9, 9:]).all()


def _kidnap_case():
    """A cart kidnapped across the store in a 20 s gap: the context, the measurements
    and the true trajectory."""
    store = make_store()
    rng = np.random.default_rng(5)
    ctx = StoreContext(store.ref_pos_m, store.ref_heading_rad,
                       calibration_pairs(store, np.random.default_rng(123), n_videos=2, n_frames=300,
                                         outlier_prob=0.05), None, 0)
    far = np.array([8.0, store.aisle_y_m[-1] - store.aisle_y_m[0]])
    tr = simulate_trajectory(store, 240, rng, gaps=[(120, 20.0)], kidnaps={120: far})
    return ctx, simulate_measurements(tr, store, rng, outlier_prob=0.05), tr


@pytest.mark.parametrize("association", ["em", "max-mixture"])
def test_smoother_rounds_step_by_step_equal_smooth(association, tmp_path):
    """The smoother's rounds advanced one at a time (``_Rounds``, as the start selection
    does) give ``smooth``'s result after as many rounds, bit for bit, and go on from
    there as one call would."""
    from carttrack.trackers.smoother import _Rounds
    ctx, meas, _ = _kidnap_case()
    cfg = tmp_path / "smoother.toml"
    cfg.write_text(f'[smoother]\nassociation = "{association}"\n')
    ctx.config_path = cfg
    tr = make_tracker("smoother", ctx)
    terms = tr.model.prepare(meas)
    starts, _ = tr.start(meas, terms)
    fac = tr.factors(meas, terms)
    fac.speeds_from(starts["pf"])
    it = _Rounds(tr, meas, terms, starts["sequence"], fac)
    for k in (1, 2, 4):
        while it.rounds < k and it.step():
            pass
        a, b = it.result(), tr.smooth(meas, terms, starts["sequence"], k, fac)
        assert a.rounds == b.rounds and a.converged == b.converged
        assert np.array_equal(a.est, b.est) and np.array_equal(a.chosen, b.chosen) and a.objective == b.objective


def test_sequence_early_drop_stops_a_start_that_cannot_catch_up(tmp_path):
    """``smoother.sequence_early_drop`` (default on): after a selection round before the
    last, a start whose objective trails the leader's by more than
    ``sequence_drop_margin`` plus its last round's gain times the rounds left goes no
    further. A second start 2 m off the particle filter's is dropped after round 1 (its
    recorded objective is its round-1 one, and the rule's inequality holds); the leader
    goes on as it would have, so the output is the one with the drop off, bit for bit. A
    margin that nothing exceeds drops nothing, also bit for bit."""
    from carttrack.trackers.smoother import SmootherTracker
    ctx, meas, _ = _kidnap_case()

    class Shifted:  # the tracker's own start, its "sequence" replaced by the PF's shifted 2 m
        def __init__(self, inner):
            self.inner, self.pf = inner, inner.pf

        def __call__(self, m, terms):
            s, pf = self.inner(m, terms)
            bad = s["pf"].copy()
            bad[:, 0] += 2.0
            return {"pf": s["pf"], "sequence": bad}, pf

    outs = {}
    for name, body in (("off", "sequence_early_drop = false"), ("on", ""), ("huge", "sequence_drop_margin = 1e5")):
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text(f"[smoother]\n{body}\n")
        ctx.config_path = cfg
        base = make_tracker("smoother", ctx)
        tr = SmootherTracker(base.cfg, base.model, base.map, 0, start=Shifted(base.start))
        outs[name] = (tr, tr.track(meas))
    off, on, huge = (outs[k][1] for k in ("off", "on", "huge"))
    assert off.extra["dropped_after_round"] == {} and huge.extra["dropped_after_round"] == {}
    assert on.extra["dropped_after_round"] == {"sequence": 1} and on.extra["start"] == off.extra["start"] == "pf"
    for o in (on, huge):
        assert np.array_equal(o.pos_m, off.pos_m) and np.array_equal(o.heading_rad, off.heading_rad)
        assert np.array_equal(o.cov, off.cov) and o.extra["objectives"]["pf"] == off.extra["objectives"]["pf"]
    assert huge.extra["objectives"] == off.extra["objectives"]
    tr = outs["on"][0]
    terms = tr.model.prepare(meas)
    starts, _ = tr.start(meas, terms)
    fac = tr.factors(meas, terms)
    fac.speeds_from(starts["pf"])
    obj = {n: [tr.smooth(meas, terms, x, k, fac).objective for k in (0, 1)] for n, x in starts.items()}
    assert on.extra["objectives"]["sequence"] == obj["sequence"][1]
    sc = tr.cfg.smoother
    assert sc.sequence_drop_margin == 10.0 and sc.sequence_select_rounds == 3
    gain = obj["sequence"][0] - obj["sequence"][1]
    assert obj["sequence"][1] - obj["pf"][1] > sc.sequence_drop_margin + 2 * gain
