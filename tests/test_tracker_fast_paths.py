"""The trackers' fast paths (issue 17 item 3) give the values of the plain formulas bit for bit."""
from __future__ import annotations

import numpy as np
import pytest

from carttrack.angles import circular_mean_rad, wrap_rad
from carttrack.trackers import make_tracker
from carttrack.trackers.map_prior import MapPrior
from carttrack.trackers.measurement_models import MeasurementModel
from carttrack.trackers.motion import _reflect
from carttrack.trackers.pf import _PoseStats
from simulate import make_store, simulate_measurements, simulate_trajectory, store_context

EDGES = [np.pi, -np.pi, np.nan, np.inf, -np.inf, 0.0, -0.0, 2 * np.pi, -2 * np.pi, np.nextafter(np.pi, 0.0),
         np.nextafter(-np.pi, 0.0), 3 * np.pi, -3 * np.pi, 1e300]


def same_bits(a, b) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and np.array_equal(np.isnan(a), np.isnan(b)) and np.array_equal(
        a[~np.isnan(a)].view(np.int64), b[~np.isnan(b)].view(np.int64))


@pytest.mark.parametrize("scale", [0.3, 2.0, 10.0, 1e4])
def test_wrap_rad_is_the_formula_bit_for_bit(scale):
    rng = np.random.default_rng(0)
    a = np.concatenate([EDGES, rng.normal(0.0, scale, 5000)])
    with np.errstate(invalid="ignore"):
        ref = (a + np.pi) % (2.0 * np.pi) - np.pi
        got = wrap_rad(a)
    assert same_bits(got, ref)
    assert np.nanmin(got) >= -np.pi and np.nanmax(got) < np.pi
    assert same_bits(wrap_rad(a[:5]), ref[:5])                          # short arrays: the plain formula
    assert wrap_rad(np.float64(4.0)) == (4.0 + np.pi) % (2 * np.pi) - np.pi  # a scalar stays a float
    x = a.copy()
    wrap_rad(x)
    assert same_bits(x, a)                                              # the input is not modified


@pytest.mark.parametrize("scale", [0.05, 0.3, 3.0, 100.0])
def test_reflect_is_the_formula_bit_for_bit(scale):
    rng = np.random.default_rng(1)
    lo, hi = -0.3, 1.5
    v = np.concatenate([[np.nan, lo, hi, -0.0, np.nextafter(hi, 9.0)], rng.normal(0.7, scale, 3000)])
    span = hi - lo
    with np.errstate(invalid="ignore"):
        y = np.mod(v - lo, 2 * span)
        ref = lo + np.where(y > span, 2 * span - y, y)
        got = _reflect(v.copy(), lo, hi)
    assert same_bits(got, ref)
    assert np.nanmin(got) >= lo and np.nanmax(got) <= hi


def test_pose_stats_do_not_depend_on_the_block_and_equal_the_plain_statistics():
    rng = np.random.default_rng(2)
    n, p = 37, 200
    xs = [np.column_stack([rng.normal(0, 5, p), rng.normal(0, 5, p), rng.uniform(-np.pi, np.pi, p),
                           rng.uniform(0, 1.4, p)]) for _ in range(n)]
    ws = [rng.random(p) for _ in range(n)]
    outs = []
    for block, with_trig in ((1, False), (16, True), (128, True), (7, False)):
        out = (np.zeros((n, 2)), np.zeros(n), np.zeros((n, 3, 3)), np.zeros(n))
        st = _PoseStats(*out, p, block=block)
        for i in range(n):
            trig = np.column_stack([np.cos(xs[i][:, 2]), np.sin(xs[i][:, 2])]) if with_trig else None
            st.add(i, xs[i], ws[i], trig)
        st.flush()
        outs.append(out)
    for o in outs[1:]:
        assert all(same_bits(a, b) for a, b in zip(o, outs[0]))
    pos, head, cov, speed = outs[0]
    for i in (0, 17, 36):
        w = ws[i] / ws[i].sum()
        assert same_bits(head[i], circular_mean_rad(xs[i][:, 2], w))
        np.testing.assert_allclose(pos[i], w @ xs[i][:, :2], rtol=1e-12, atol=1e-12)
        r = np.column_stack([xs[i][:, :2] - pos[i], wrap_rad(xs[i][:, 2] - head[i])])
        np.testing.assert_allclose(cov[i], (r * w[:, None]).T @ r, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(speed[i], w @ xs[i][:, 3], rtol=1e-12)


@pytest.fixture(scope="module")
def terms():
    store = make_store()
    rng = np.random.default_rng(3)
    tr = simulate_trajectory(store, 60, rng)
    return MeasurementModel().prepare(simulate_measurements(tr, store, rng, outlier_prob=0.2))


def test_loglik_with_the_callers_trig_equals_its_own(terms):
    rng = np.random.default_rng(4)
    for i in (0, 10, 59):
        xy = terms.pos_m[i, 0] + rng.normal(0, 2.0, (500, 2))
        h = rng.uniform(-np.pi, np.pi, 500)
        X = np.column_stack([xy, h])  # strided columns, as the particle filter passes them
        trig = np.column_stack([np.cos(X[:, 2]), np.sin(X[:, 2])])
        own = terms.loglik(i, X[:, :2], X[:, 2]).copy()
        assert same_bits(terms.loglik(i, X[:, :2], X[:, 2], trig), own)
        assert same_bits(terms.loglik(i, xy, h), own)  # the kept feature buffer carries nothing over
        assert np.all(np.isfinite(own))


def test_map_prior_of_positions_equals_the_per_coordinate_path():
    rng = np.random.default_rng(5)
    prior = MapPrior.from_poses(rng.uniform(0, 20, (400, 2)))
    xy = np.concatenate([rng.uniform(-5, 25, (2000, 2)), [[np.nan, 1.0], [1.0, np.inf], [-1e9, 1e9]]])
    got = prior.log_prob(xy)
    one_by_one = np.array([prior.log_prob(p) for p in xy])  # (2,) positions: the per-coordinate path
    assert same_bits(got, one_by_one)
    assert same_bits(prior.log_prob(xy.reshape(1, -1, 2))[0], got)
    assert np.all(got[-3:] == prior.log_floor)


def test_pf_output_is_the_same_with_and_without_the_shared_trig(monkeypatch):
    """The filter hands its (cos, sin) of the headings to the likelihood and the statistics;
    computing them again in both gives the same trajectory bit for bit."""
    store = make_store()
    ctx = store_context(store)
    rng = np.random.default_rng(6)
    tr = simulate_trajectory(store, 120, rng)
    meas = simulate_measurements(tr, store, rng, outlier_prob=0.2)
    a = make_tracker("pf", ctx).track(meas)
    from carttrack.trackers import pf as pf_module
    real_add = pf_module._PoseStats.add
    monkeypatch.setattr(pf_module._PoseStats, "add", lambda self, i, X, w, trig=None: real_add(self, i, X, w))
    real_loglik = type(MeasurementModel().prepare(meas)).loglik
    monkeypatch.setattr(type(MeasurementModel().prepare(meas)), "loglik",
                        lambda self, i, xy, h, trig=None: real_loglik(self, i, xy, h))
    b = make_tracker("pf", ctx).track(meas)
    assert same_bits(a.pos_m, b.pos_m) and same_bits(a.heading_rad, b.heading_rad) and same_bits(a.cov, b.cov)


def test_tracker_speed_reports_whether_two_checkouts_give_the_same_output(tmp_path):
    import importlib.util
    from pathlib import Path
    script = Path(__file__).resolve().parents[1] / "evaluation" / "tracker_speed.py"
    spec = importlib.util.spec_from_file_location("tracker_speed", script)
    ts = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ts)
    rng = np.random.default_rng(7)
    a = {"pf/pos_m": rng.random((5, 2)), "pf/heading_rad": np.array([3.14, -3.14, 0, 1, 2]), "pf/cov": np.eye(3)[None]}
    b = {**a, "pf/heading_rad": np.array([-3.14, -3.14, 0, 1, 2])}
    np.savez(tmp_path / "a.npz", **a)
    np.savez(tmp_path / "b.npz", **b)
    np.savez(tmp_path / "c.npz", **a)
    rows = ts.output_rows({"before": tmp_path / "a.npz", "after": tmp_path / "b.npz"}, ["pf"]).splitlines()
    assert rows[2].startswith("| pf | 0.0e+00 | 3.2e-03 | 0.0e+00 | no |")  # wrapped: 2 pi - 6.28, not 6.28
    rows = ts.output_rows({"before": tmp_path / "a.npz", "after": tmp_path / "c.npz"}, ["pf"]).splitlines()
    assert rows[2].endswith("| yes |")


def test_tracker_speed_lovo_rule_verdict():
    """``tracker_speed.py --lovo-compare``: a method whose pooled error rises by more than
    0.002 m, or one of whose videos rises by more than 0.01 m, fails; an unchanged one is
    'same'; a small rise passes."""
    import importlib.util
    from pathlib import Path
    script = Path(__file__).resolve().parents[1] / "evaluation" / "tracker_speed.py"
    spec = importlib.util.spec_from_file_location("tracker_speed", script)
    ts = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ts)
    before = {"methods": {"cnn+smoother": {"0": [0.3, 2.0], "1": [0.2, 1.0], "all": [0.25, 1.5]},
                          "cnn+pf": {"0": [0.4, 3.0], "1": [0.3, 2.0], "all": [0.35, 2.5]}}}

    def verdict(smoother):
        after = {"methods": {"cnn+smoother": smoother, "cnn+pf": before["methods"]["cnn+pf"]}}
        table, ok = ts.lovo_rows(before, after)
        rows = {r.split(" | ")[0].strip("| "): r for r in table.splitlines() if " | all | " in r}
        assert rows["cnn+pf"].endswith("| same |")
        return ok, rows["cnn+smoother"]

    ok, row = verdict({"0": [0.301, 2.0], "1": [0.2005, 1.02], "all": [0.2508, 1.51]})
    assert ok and row.endswith("| pass |") and "+0.0008" in row
    ok, row = verdict({"0": [0.304, 2.0], "1": [0.2, 1.0], "all": [0.2521, 1.5]})   # pooled +0.0021 m
    assert not ok and "FAIL" in row
    ok, row = verdict({"0": [0.289, 2.0], "1": [0.2105, 1.0], "all": [0.2498, 1.5]})  # video 1 +0.0105 m
    assert not ok and "FAIL" in row
    ok, row = verdict({"0": [0.3, 2.0], "1": [0.2, 1.1], "all": [0.25, 1.551]})     # orientation +0.051 deg
    assert not ok and "FAIL" in row


def test_smoother_motion_graph_is_built_once_unless_the_odometry_gate_is_on(tmp_path):
    """With odometry and the gate off (``motion.odometry_gate_sigmas = 0``, the default)
    the smoother's motion graph does not depend on the estimate: one graph, every
    odometry factor in it, also for the objective (``gate=False``). With the gate on it
    is rebuilt per estimate: a wrong estimate loses factors the true one keeps, and
    ``consistent`` is the motion model's gate."""
    import dataclasses

    from simulate import simulate_odometry

    from carttrack.trackers.factor_graph import relative_pose
    store = make_store()
    rng = np.random.default_rng(8)
    truth = simulate_trajectory(store, 120, rng)
    meas = simulate_measurements(truth, store, rng)
    od, _ = simulate_odometry(truth, np.random.default_rng(2), outlier_prob=0.1)
    meas = dataclasses.replace(meas, odometry=od)
    est = np.column_stack([truth.pos_m, truth.heading_rad])
    wrong = est + np.random.default_rng(3).normal(0, [0.5, 0.5, 0.5], est.shape)
    ctx = store_context(store)
    cfg_file = tmp_path / "gate.toml"
    cfg_file.write_text("[motion]\nodometry_gate_sigmas = 2.0\n")
    sizes = {}
    for gated, c in ((False, ctx), (True, dataclasses.replace(ctx, config_path=cfg_file))):
        tr = make_tracker("smoother", c)
        fac = tr.factors(meas, tr.model.prepare(meas))
        fac.speeds_from(est)
        n_odo = sum(s is not None for s in fac.steps)
        assert n_odo > 100
        every = fac.motion_graph(est, gate=False)
        assert every.size() == len(meas) - 1 + n_odo
        a, b = fac.motion_graph(est), fac.motion_graph(wrong)
        if not gated:
            assert a is b is every
        else:
            assert a is not b and b.size() < a.size() <= every.size()
            for i in range(1, len(meas)):
                if fac.steps[i] is not None:
                    assert fac.consistent(i, wrong) == tr.motion.odometry_consistent(
                        fac.steps[i], relative_pose(wrong[i - 1], wrong[i]))
        sizes[gated] = b.size()
    assert sizes[True] < sizes[False]


def test_tracker_speed_odometry_follows_the_speed_sequence(monkeypatch):
    """``tracker_speed.py --odometry``: each video's visual odometry (estimated against
    the video's references) joined in the speed sequence's order (4 then 0); a length
    that does not match the sequence is an error."""
    import dataclasses
    import importlib.util
    from pathlib import Path
    from types import SimpleNamespace

    import carttrack.protocol as protocol
    from carttrack.odometry import Odometry
    script = Path(__file__).resolve().parents[1] / "evaluation" / "tracker_speed.py"
    spec = importlib.util.spec_from_file_location("tracker_speed", script)
    ts = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ts)
    lengths = {4: 3, 0: 2, 1: 4}
    videos = {v: SimpleNamespace(video_id=v, n=n) for v, n in lengths.items()}
    ds = SimpleNamespace(videos=videos, labelled_ids=[0, 1, 4], video=videos.__getitem__)
    seen = []

    class VO:
        def estimate(self, video, refs):
            seen.append((video.video_id, sorted(r.video_id for r in refs)))
            e = Odometry.empty(video.n, "visual")
            dth = np.r_[np.nan, np.full(video.n - 1, 0.5 * video.video_id + 0.4)]
            return Odometry(dth, np.where(np.isnan(dth), np.nan, 0.1), e.dpos_m, e.sigma_xy_m, e.dir_rad,
                            e.sigma_dir_rad, "visual")

    monkeypatch.setattr(protocol, "make_odometry", lambda cache: VO())
    meas = simulate_measurements(simulate_trajectory(make_store(), 5, np.random.default_rng(0)), make_store(),
                                 np.random.default_rng(1))
    out = ts.speed_odometry(ds, None, meas)
    assert seen == [(4, [0, 1]), (0, [1, 4])]
    np.testing.assert_allclose(out.odometry.dtheta_rad, [np.nan, 2.4, 2.4, np.nan, 0.4], atol=1e-12)
    assert out.odometry.source == "visual" and np.array_equal(out.pos_m, meas.pos_m)
    with pytest.raises(RuntimeError, match="odometry of 5 frames for a speed sequence of 4"):
        ts.speed_odometry(ds, None, dataclasses.replace(meas, names=meas.names[:4], t_s=meas.t_s[:4],
                                                        pos_m=meas.pos_m[:4], heading_rad=meas.heading_rad[:4],
                                                        score=meas.score[:4], valid=meas.valid[:4]))


def _cov_measurements(n: int = 80, k: int = 5, seed: int = 11):
    """Top-k candidates each with its own covariance (as verification's refined poses have),
    a few candidates invalid (NaN pose and covariance)."""
    from carttrack.measurement import Measurements
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 20, (n, k, 2))
    head = rng.uniform(-np.pi, np.pi, (n, k))
    a = rng.normal(0, 0.3, (n, k, 3, 3))
    cov = a @ np.swapaxes(a, -1, -2) + np.diag([0.01, 0.01, 0.001])
    valid = rng.random((n, k)) > 0.15
    valid[:, 0] = True
    pos[~valid], head[~valid], cov[~valid] = np.nan, np.nan, np.nan
    score = np.sort(rng.uniform(0.8, 0.95, (n, k)), axis=1)[:, ::-1]
    return Measurements(tuple(f"f{i}" for i in range(n)), np.arange(n) / 3.0, pos, head, score, valid, cov, None,
                        "sim")


def _fusion_loop(fac, est, rp, min_resp):
    """The per-frame loop that ``_Factors.cov_fusion`` replaced (main at 93f12dd), as arrays."""
    from carttrack.trackers.factor_graph import _rot3
    t, p = fac.terms, fac.terms.power
    idx, poses, covs = [], [], []
    for i in np.nonzero(rp.sum(1) >= min_resp)[0]:
        ks = np.nonzero(rp[i] > 1e-6)[0]
        c = np.column_stack([t.pos_m[i, ks], est[i, 2] + wrap_rad(t.heading_rad[i, ks] - est[i, 2])])
        lam = rp[i, ks, None, None] * t.inv_cov[i, ks] * p[i]
        info = lam.sum(0)
        mean = np.linalg.solve(info, np.einsum("kij,kj->i", lam, c))
        r = _rot3(float(mean[2]))
        cov = r.T @ np.linalg.inv(info) @ r
        idx.append(int(i))
        poses.append([mean[0], mean[1], wrap_rad(mean[2])])
        covs.append(0.5 * (cov + cov.T))
    return np.array(idx, int), np.array(poses, float).reshape(-1, 3), np.array(covs).reshape(-1, 3, 3)


def test_cov_fusion_equals_the_per_frame_loop():
    """The EM factors of candidates with their own covariances, every frame at once, are the
    per-frame loop's (to float rounding; bit for bit on the real data, see
    results_tracker_speed.md): unused candidates (responsibility <= 1e-6, NaN padding) add
    nothing, frames under ``min_resp`` get no factor."""
    from carttrack.config import load_config
    from carttrack.trackers.factor_graph import _Factors
    meas = _cov_measurements()
    terms = MeasurementModel().prepare(meas)
    assert not terms.isotropic
    cfg = load_config("smoother")
    fac = _Factors(cfg, terms, meas.t_s)
    rng = np.random.default_rng(12)
    n, k = terms.valid.shape
    est = np.column_stack([terms.pos_m[:, 0] + rng.normal(0, 0.5, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    rp = rng.random((n, k)) * terms.valid
    rp[rng.random((n, k)) < 0.2] = 1e-7             # below the candidate cut
    rp[:7] *= 1e-3                                    # frames below min_resp
    rp[7] = 0.0
    rp[8, 1:] = 0.0                                   # one candidate only
    idx, pose, cov = fac.cov_fusion(est, rp, 0.02)
    ref = _fusion_loop(fac, est, rp, 0.02)
    assert np.array_equal(idx, ref[0]) and 0 < len(idx) < n and not set(range(8)) & set(idx.tolist()) - {8}
    np.testing.assert_allclose(pose, ref[1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cov, ref[2], rtol=1e-11, atol=1e-14)
    assert np.all(np.isfinite(pose)) and np.all(np.isfinite(cov))
    rf, ru, _ = terms.responsibilities(est[:, :2], est[:, 2])  # em_unaries' own responsibilities
    idx2, pose2, _ = fac.cov_fusion(est, rf + ru, 0.02)
    out = fac.em_unaries(est, 0.02)  # the factors carry those poses
    assert sorted(out) == idx2.tolist() and len(idx2) > 0
    for j in (0, len(idx2) - 1):
        f = out[int(idx2[j])].prior()
        np.testing.assert_allclose([f.x(), f.y(), f.theta()], pose2[j], atol=1e-12)
    import carttrack.trackers.factor_graph as fg
    blocks = fg.FUSION_BLOCK
    try:
        fg.FUSION_BLOCK = 7  # blocks of frames: each frame's arithmetic is its own
        small = fac.cov_fusion(est, rp, 0.02)
    finally:
        fg.FUSION_BLOCK = blocks
    assert np.array_equal(small[0], idx) and same_bits(small[1], pose) and same_bits(small[2], cov)
    empty = fac.cov_fusion(est, np.zeros((n, k)), 0.02)
    assert empty[0].shape == (0,) and empty[1].shape == (0, 3) and empty[2].shape == (0, 3, 3)


def test_cov_likelihood_equals_the_einsum_quadratic_form():
    """The particle filter's likelihood with per-candidate covariances sums the quadratic form's
    nine terms itself; the values are einsum's (bit for bit where einsum sums a-major, as here)."""
    terms = MeasurementModel().prepare(_cov_measurements())
    rng = np.random.default_rng(13)
    for i in (0, 31, 79):
        xy = np.nan_to_num(terms.pos_m[i, 0]) + rng.normal(0, 2.0, (300, 2))
        h = rng.uniform(-np.pi, np.pi, 300)
        got = terms._cov_comp(i, xy, h)
        r = np.stack([xy[:, 0, None] - terms.pos_m[i, None, :, 0], xy[:, 1, None] - terms.pos_m[i, None, :, 1],
                      wrap_rad(h[:, None] - terms.heading_rad[i, None, :])], axis=-1)
        q = np.einsum("pki,kij,pkj->pk", r, terms.inv_cov[i], r)
        ref = terms.logw[i] + terms.log_norm[i] - 0.5 * q
        ok = np.isfinite(ref)
        assert np.array_equal(ok, np.isfinite(got))
        np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-13, atol=1e-10)


def test_tracker_speed_verified_sequence_carries_the_evidence_in_order(monkeypatch):
    """``tracker_speed.py --verify``: each video's candidates verified against the video's
    references, joined in the speed sequence's order (4 then 0) with their evidence, so the
    trackers take the per-candidate covariance path; a length that does not match is an error."""
    import dataclasses
    import importlib.util
    from pathlib import Path
    from types import SimpleNamespace

    import carttrack.localizers.registry as registry
    import carttrack.protocol as protocol
    from carttrack.measurement import GeometricEvidence
    script = Path(__file__).resolve().parents[1] / "evaluation" / "tracker_speed.py"
    spec = importlib.util.spec_from_file_location("tracker_speed", script)
    ts = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ts)
    store = make_store()
    sims = {v: simulate_measurements(simulate_trajectory(store, n, np.random.default_rng(v)), store,
                                     np.random.default_rng(10 + v)) for v, n in {4: 3, 0: 2}.items()}
    videos = {v: SimpleNamespace(video_id=v, n=len(m)) for v, m in sims.items()} | {1: SimpleNamespace(video_id=1)}
    ds = SimpleNamespace(videos=videos, labelled_ids=[0, 1, 4], video=videos.__getitem__)
    seen = []

    class Loc:
        def fit(self, refs):
            self.refs = sorted(r.video_id for r in refs)
            return self

        def localize(self, video):
            return sims[video.video_id]

    class Geo:
        def verify(self, m, video, refs):
            seen.append((video.video_id, sorted(r.video_id for r in refs)))
            n, k = m.valid.shape
            ev = GeometricEvidence(np.full((n, k), video.video_id + 1), np.ones((n, k), bool), np.zeros(n, bool),
                                   np.tile(np.eye(3), (n, 1, 1)))
            return dataclasses.replace(m, evidence=ev)

    monkeypatch.setattr(registry, "make_localizer", lambda name, cache, k=10: Loc())
    monkeypatch.setattr(protocol, "make_geometry", lambda cache: Geo())
    joined = dataclasses.replace(sims[4], names=sims[4].names + sims[0].names,
                                 t_s=np.r_[sims[4].t_s, sims[0].t_s + 100.0],
                                 pos_m=np.concatenate([sims[4].pos_m, sims[0].pos_m]),
                                 heading_rad=np.concatenate([sims[4].heading_rad, sims[0].heading_rad]),
                                 score=np.concatenate([sims[4].score, sims[0].score]),
                                 valid=np.concatenate([sims[4].valid, sims[0].valid]))
    out = ts.speed_verified(ds, None, joined)
    assert seen == [(4, [0, 1]), (0, [1, 4])]
    assert out.evidence.inliers[:, 0].tolist() == [5, 5, 5, 1, 1]
    assert np.array_equal(out.pos_m, joined.pos_m) and np.array_equal(out.t_s, joined.t_s)
    with pytest.raises(RuntimeError, match="verified 5 frames for a speed sequence of 4"):
        ts.speed_verified(ds, None, dataclasses.replace(joined, names=joined.names[:4], t_s=joined.t_s[:4],
                                                        pos_m=joined.pos_m[:4], heading_rad=joined.heading_rad[:4],
                                                        score=joined.score[:4], valid=joined.valid[:4]))
