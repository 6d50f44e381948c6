"""Issue 15: the trackers' covariance, measured (coverage, NEES) and calibrated on the
reference videos only (carttrack/uncertainty.py). Synthetic, seeded, closed-form where possible."""
from __future__ import annotations

import numpy as np
import pytest

from carttrack import uncertainty as U
from carttrack.data import load_dataset
from carttrack.measurement import Measurements, Trajectory
from carttrack.trackers import StoreContext


def _covs(rng, n, lo=0.05, hi=1.0):
    """n random 2x2 position covariances with stds spread over [lo, hi] m."""
    s1, s2 = np.exp(rng.uniform(np.log(lo), np.log(hi), (2, n)))
    a = rng.uniform(0, np.pi, n)
    r = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -2)
    return np.einsum("nij,nj,nkj->nik", r, np.stack([s1 ** 2, s2 ** 2], -1), r)


def _draw(rng, cov):
    return np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((len(cov), 2)))


def _traj(pos, heading, cov3):
    n = len(pos)
    return Trajectory(tuple(f"f{i}" for i in range(n)), np.arange(n) / 3.0, pos, heading, cov3, source="test")


def _cov3(cp, var_h):
    c = np.zeros((len(cp), 3, 3))
    c[:, :2, :2] = cp
    c[:, 2, 2] = var_h
    return c


def test_position_nees_closed_form():
    c = np.array([[[4.0, 0.0], [0.0, 1.0]], [[2.0, 1.0], [1.0, 2.0]], [[1.0, 0.0], [0.0, 0.0]]])
    e = np.array([[2.0, 1.0], [1.0, -1.0], [0.0, 0.5]])
    n = U.position_nees(e, c)
    assert n[0] == pytest.approx(4 / 4 + 1 / 1)
    assert n[1] == pytest.approx(np.array([1.0, -1.0]) @ np.linalg.inv(c[1]) @ np.array([1.0, -1.0]))
    assert n[2] == np.inf  # a degenerate ellipse covers nothing off its centre
    assert U.position_nees(np.zeros((1, 2)), np.zeros((1, 2, 2)))[0] == 0.0


def test_coverage_of_draws_from_the_stated_gaussian_is_nominal():
    rng = np.random.default_rng(0)
    n = 40000
    cp = _covs(rng, n)
    sh = np.exp(rng.uniform(np.log(0.005), np.log(0.3), n))
    truth_p, truth_h = rng.uniform(-20, 20, (n, 2)), rng.uniform(-np.pi, np.pi, n)
    traj = _traj(truth_p + _draw(rng, cp), truth_h + sh * rng.standard_normal(n), _cov3(cp, sh ** 2))
    c = U.CoverageStats.of(traj, truth_p, truth_h)
    assert c.frames == n
    for got, want in ((c.pos_cover_68, 0.68), (c.pos_cover_95, 0.95), (c.heading_cover_68, 0.68),
                      (c.heading_cover_95, 0.95)):
        assert got == pytest.approx(want, abs=0.01)
    assert c.pos_nees_mean == pytest.approx(2.0, rel=0.05)
    assert c.pos_nees_median == pytest.approx(2 * np.log(2), rel=0.05)
    assert c.heading_nees_mean == pytest.approx(1.0, rel=0.05)
    rel = U.reliability(U.FrameNEES.of(traj, truth_p, truth_h))
    assert all(abs(o - e) < 0.015 for e, o in rel["position"] + rel["heading"])
    # an over-confident covariance (true errors 4x the variance) is seen as such
    small = U.CoverageStats.of(_traj(traj.pos_m, traj.heading_rad, _cov3(cp / 4, sh ** 2 / 4)), truth_p, truth_h)
    assert small.pos_cover_95 == pytest.approx(1 - np.exp(-5.991 / 8), abs=0.01)  # chi2(2) cdf at 5.991/4


def test_heading_errors_are_wrapped():
    traj = _traj(np.zeros((2, 2)), np.array([np.pi - 0.01, -np.pi + 0.01]), _cov3(np.tile(np.eye(2), (2, 1, 1)),
                                                                                  np.full(2, 0.02 ** 2)))
    n = U.FrameNEES.of(traj, np.zeros((2, 2)), np.array([-np.pi + 0.01, np.pi - 0.01]))
    assert n.heading == pytest.approx([1.0, 1.0])  # 0.02 rad across the wrap, not 2 pi - 0.02


def test_calibration_recovers_a_known_inflation_and_holds_on_fresh_draws():
    rng = np.random.default_rng(1)
    n = 8000
    cp = _covs(rng, n)
    sh = np.exp(rng.uniform(np.log(0.005), np.log(0.2), n))
    k_pos, k_h = 3.0, 2.0
    sample = U.ErrorSample(_draw(rng, k_pos * cp), cp, np.sqrt(k_h) * sh * rng.standard_normal(n), sh ** 2)
    cal = U.fit_from_errors(sample)
    assert cal.pos_scale == pytest.approx(k_pos, rel=0.15) and cal.pos_floor_m <= 0.05
    assert cal.heading_scale == pytest.approx(k_h, rel=0.15) and cal.heading_floor_rad <= np.radians(0.3)
    # fresh draws of the same process: calibrated coverage nominal, raw coverage not
    cp2 = _covs(rng, n)
    truth = np.zeros((n, 2))
    traj = _traj(_draw(rng, k_pos * cp2), np.sqrt(k_h) * 0.05 * rng.standard_normal(n), _cov3(cp2, 0.05 ** 2))
    raw = U.CoverageStats.of(traj, truth, np.zeros(n))
    after = U.CoverageStats.of(cal.apply(traj), truth, np.zeros(n))
    assert raw.pos_cover_95 < 0.85
    assert after.pos_cover_95 == pytest.approx(0.95, abs=0.015) and after.pos_cover_68 == pytest.approx(0.68, abs=0.02)
    assert after.heading_cover_95 == pytest.approx(0.95, abs=0.015)


def test_calibration_recovers_a_known_floor_from_the_runs_offsets():
    """Every run (video) offset by a constant of RMS 0.3 m per axis and 1.5 deg: the floors are
    those offsets' RMS, the scales stay 1 (the within-run errors are as stated)."""
    rng = np.random.default_rng(2)
    n_run, n = 8, 1500
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]] * 2, float)
    err, cov, herr, var, run = [], [], [], [], []
    for i in range(n_run):
        cp = _covs(rng, n, 0.02, 0.8)
        sh = np.exp(rng.uniform(np.log(0.005), np.log(0.05), n))
        err.append(_draw(rng, cp) + 0.3 * signs[i])
        herr.append(sh * rng.standard_normal(n) + np.radians(1.5) * signs[i, 0])
        cov.append(cp), var.append(sh ** 2), run.append(np.full(n, i))
    sample = U.ErrorSample(*(np.concatenate(x) for x in (err, cov, herr, var, run)))
    cal = U.fit_from_errors(sample)
    assert cal.info["floors"] == "run offsets"
    assert cal.pos_floor_m == pytest.approx(0.3, abs=0.02)
    assert cal.heading_floor_rad == pytest.approx(np.radians(1.5), rel=0.05)
    # without the runs (one pooled run) the floors are fitted on the grid instead
    one = U.fit_from_errors(U.ErrorSample(*(np.concatenate(x) for x in (err, cov, herr, var))))
    assert one.info["floors"] == "fitted" and one.pos_floor_m > 0.1


def test_apply_keeps_psd_and_identity_changes_nothing():
    rng = np.random.default_rng(3)
    n = 50
    a = rng.standard_normal((n, 3, 3))
    cov = a @ np.swapaxes(a, 1, 2)
    traj = _traj(rng.standard_normal((n, 2)), rng.uniform(-3, 3, n), cov)
    same = U.CovarianceCalibration().apply(traj)
    assert np.array_equal(same.cov, cov) and U.CovarianceCalibration().is_identity
    cal = U.CovarianceCalibration(2.5, 0.2, 0.5, 0.01)
    out = cal.apply(traj)
    assert np.all(np.linalg.eigvalsh(out.cov) > -1e-12)
    assert out.cov[:, 0, 0] == pytest.approx(2.5 * cov[:, 0, 0] + 0.04)
    assert out.cov[:, 2, 2] == pytest.approx(0.5 * cov[:, 2, 2] + 1e-4)
    assert out.cov[:, 0, 2] == pytest.approx(np.sqrt(1.25) * cov[:, 0, 2])
    assert np.array_equal(out.pos_m, traj.pos_m) and out.extra["covariance_calibration"]["pos_scale"] == 2.5
    no_cov = _traj(traj.pos_m, traj.heading_rad, None)
    assert cal.apply(no_cov) is no_cov


@pytest.mark.parametrize("kw, match", [({"pos_scale": 0.0}, "pos_scale"), ({"heading_scale": np.nan}, "heading_scale"),
                                       ({"pos_floor_m": -0.1}, "pos_floor_m"),
                                       ({"heading_floor_rad": np.inf}, "heading_floor_rad")])
def test_bad_calibration_parameters_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        U.CovarianceCalibration(**kw)


def test_bad_inputs_are_clear_errors():
    traj = _traj(np.zeros((3, 2)), np.zeros(3), None)
    with pytest.raises(ValueError, match="no covariance"):
        U.CoverageStats.of(traj, np.zeros((3, 2)), np.zeros(3))
    cov = _cov3(np.tile(np.eye(2), (3, 1, 1)), np.ones(3))
    cov[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"frame 1 \(f1\): covariance is not finite"):
        U.CoverageStats.of(_traj(np.zeros((3, 2)), np.zeros(3), cov), np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="ground truth has shapes"):
        U.CoverageStats.of(_traj(np.zeros((3, 2)), np.zeros(3), np.abs(cov)), np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="level"):
        U.coverage(np.ones(3), 1.0, 2)
    with pytest.raises(ValueError, match=r"expected \(N, 3, 3\)"):
        U.CovarianceCalibration().apply_cov(np.zeros((3, 2, 2)))
    few = U.fit_from_errors(U.ErrorSample(np.zeros((5, 2)), np.tile(np.eye(2), (5, 1, 1)), np.zeros(5), np.ones(5)))
    assert few.is_identity and "too few reference frames" in few.info["reason"]


# --- the fit never sees the query -------------------------------------------------------

class _Video:
    def __init__(self, vid, pos, heading):
        self.video_id, self.pos_m, self.heading_rad = vid, pos, heading
        self.names = tuple(f"{vid}L{i:06d}.jpg" for i in range(len(pos)))
        self.labelled = True


def _pair(rng, vid, n=400, k_pos=4.0):
    """A reference video and its 'measurements': the truth plus errors 2x the std a fake tracker states."""
    pos = np.cumsum(rng.normal(0, 0.1, (n, 2)), 0)
    heading = rng.uniform(-np.pi, np.pi, n)
    meas = Measurements(tuple(f"{vid}L{i:06d}.jpg" for i in range(n)), np.arange(n) / 3.0,
                        (pos + np.sqrt(k_pos) * 0.2 * rng.standard_normal((n, 2)))[:, None, :],
                        (heading + 0.02 * rng.standard_normal(n))[:, None], np.ones((n, 1)), np.ones((n, 1), bool),
                        source=f"fake{vid}")
    return meas, _Video(vid, pos, heading)


class _FakeTracker:
    """Candidate 0 with a stated std of 0.2 m and 0.02 rad; records what it was built from and tracked."""

    log: list = []

    def __init__(self, ctx):
        self.ctx = ctx

    def track(self, meas):
        _FakeTracker.log.append((meas.source, [getattr(m, "source", None) for m, _ in self.ctx.calibration],
                                 len(self.ctx.ref_pos_m)))
        n = len(meas)
        return Trajectory(meas.names, meas.t_s, meas.pos_m[:, 0], meas.heading_rad[:, 0],
                          _cov3(np.tile(0.04 * np.eye(2), (n, 1, 1)), np.full(n, 0.02 ** 2)))


@pytest.fixture
def fake_tracker(monkeypatch):
    import carttrack.trackers as T
    _FakeTracker.log = []
    monkeypatch.setattr(T, "make_tracker", lambda name, ctx: _FakeTracker(ctx))
    U._CACHE.clear()
    return _FakeTracker.log


def test_reference_runs_track_each_pair_with_the_others_only(fake_tracker):
    rng = np.random.default_rng(4)
    pairs = [_pair(rng, v) for v in (0, 1, 2)]
    ctx = StoreContext(np.concatenate([v.pos_m for _, v in pairs]), np.concatenate([v.heading_rad for _, v in pairs]),
                       pairs, None, 0)
    runs = U.reference_runs("smoother", ctx)
    assert [v.video_id for _, v, _ in runs] == [0, 1, 2]
    assert all(m is p[0] for (_, _, m), p in zip(runs, pairs))  # with the measurements each was tracked from
    for tracked, calib, n_map in fake_tracker:
        assert tracked not in calib and len(calib) == 2 and n_map == 800  # its own poses not in the map either
    cal = U.fit_covariance_calibration("smoother", ctx)
    # errors 2x the stated std (a constant covariance: scale and floor trade off; the variance is what counts)
    stated = _cov3(0.04 * np.eye(2)[None], np.full(1, 0.02 ** 2))
    assert cal.apply_cov(stated)[0, 0, 0] == pytest.approx(4 * 0.04, rel=0.2)
    assert cal.apply_cov(stated)[0, 2, 2] == pytest.approx(0.02 ** 2, rel=0.2)
    assert cal.info["runs"] == 3 and cal.info["tracker"] == "smoother"
    assert "fitted on 1200 frames of 3 reference runs" in cal.summary()


def test_fit_is_cached_in_memory_and_on_disk(fake_tracker, tmp_path):
    rng = np.random.default_rng(5)
    pairs = [_pair(rng, v) for v in (0, 1)]
    ctx = StoreContext(np.zeros((0, 2)), np.zeros(0), pairs, None, 0)
    a = U.fit_covariance_calibration("pf", ctx, tmp_path)
    n_tracks = len(fake_tracker)
    assert U.fit_covariance_calibration("pf", ctx, tmp_path) is a and len(fake_tracker) == n_tracks
    U._CACHE.clear()
    b = U.fit_covariance_calibration("pf", ctx, tmp_path)  # from the disk
    assert len(fake_tracker) == n_tracks and b.params() == a.params() and b.info["runs"] == 2
    assert len(list((tmp_path / "covariance").glob("pf-*.json"))) == 1
    U._CACHE.clear()
    c = U.fit_covariance_calibration("ukf", ctx, tmp_path)  # another tracker: another fit
    assert len(fake_tracker) > n_tracks and c.info["tracker"] == "ukf"
    # too few pairs: the identity, with its reason
    one = U.fit_covariance_calibration("pf", StoreContext(np.zeros((0, 2)), np.zeros(0), pairs[:1], None, 0))
    assert one.is_identity and "fewer than two" in one.info["reason"]


class FakeLocalization:
    """Fold localizations from the ground truth plus a fixed offset (no model)."""

    def localize_all(self, lname, video, refs, searches):
        from carttrack.protocol import FoldLocalization
        n = len(video)
        m = Measurements(tuple(video.names), video.t_s.copy(), video.pos_m[:, None, :] + 0.3,
                         video.heading_rad[:, None] + 0.05, np.ones((n, 1)), np.ones((n, 1), bool), None, None,
                         f"fake:{lname}")
        return {how: FoldLocalization(m, 0.01) for how in searches}


@pytest.fixture
def fake_store(monkeypatch):
    import carttrack.protocol as P

    def fake_store_context(lname, refs, cache_dir, k, seed, calibrate=True, progress=False, geometry=None,
                           odometry=None):
        return StoreContext(np.concatenate([r.pos_m for r in refs]), np.concatenate([r.heading_rad for r in refs]),
                            [(FakeLocalization().localize_all(lname, r, [], ("nn",))["nn"].measurements, r)
                             for r in refs], None, seed)
    monkeypatch.setattr(P, "store_context", fake_store_context)
    monkeypatch.setattr(P, "make_tracker", lambda name, ctx: _FakeTracker(ctx))
    return P


def test_evaluate_fits_on_the_reference_videos_not_the_query(tiny_dataset, monkeypatch, fake_store):
    import carttrack.uncertainty as UU
    P = fake_store
    seen = []

    def fake_fit(tracker, ctx, cache_dir=None, levels=UU.FIT_LEVELS):
        seen.append((tracker, sorted(v.video_id for _, v in ctx.calibration)))
        return UU.CovarianceCalibration(9.0, 0.0, 1.0, 0.0, info={"frames": 1, "runs": 2})

    monkeypatch.setattr(UU, "fit_covariance_calibration", fake_fit)
    ds = load_dataset(tiny_dataset)
    ev = P.evaluate_lovo(ds, ["cnn"], ["none", "ukf"], fold_localizer=FakeLocalization(), verify=False,
                         odometry=False)
    assert seen == [("ukf", [1, 2]), ("ukf", [0, 2]), ("ukf", [0, 1])]
    r = ev.get("cnn+ukf", 1)
    assert r.trajectory.cov[:, 0, 0] == pytest.approx(9.0 * r.raw_trajectory.cov[:, 0, 0])
    assert ev.calibrated_covariance("cnn+ukf") and ev.coverage("cnn") is None
    assert ev.coverage("cnn+ukf", raw=True).pos_nees_mean == pytest.approx(9.0 * ev.coverage("cnn+ukf").pos_nees_mean)
    assert any("video 1 cnn+ukf: covariance calibration position x9.00" in n for n in ev.notes)
    off = P.evaluate_lovo(ds, ["cnn"], ["ukf"], fold_localizer=FakeLocalization(), verify=False, odometry=False,
                          calibrate_covariance=False, videos=[0])
    assert len(seen) == 3 and off.get("cnn+ukf", 0).raw_trajectory is None
    assert not off.calibrated_covariance("cnn+ukf")


def test_evaluate_calibrates_a_regressor_on_its_validation_run(tiny_dataset, monkeypatch, fake_store):
    """A regressor (no calibration pairs): its output covariance is fitted on the fold's fitted localizer's
    validation run, never on the query."""
    import carttrack.uncertainty as UU
    P = fake_store
    monkeypatch.setattr(P, "store_context", lambda lname, refs, *a, **k: StoreContext(
        np.concatenate([r.pos_m for r in refs]), np.concatenate([r.heading_rad for r in refs]), [], None, 0))
    seen = []

    class FakeRegressor:
        def __init__(self, refs):
            self.refs = refs

        def validation_run(self):
            val = self.refs[-1]
            return FakeLocalization().localize_all("posenet", val, [], ("nn",))["nn"].measurements, val, self.refs[:-1]

    class Folds(FakeLocalization):
        def fitted(self, lname, video, refs):
            return FakeRegressor(refs)

    def fake_val_fit(tracker, ctx, run, cache_dir=None, odometry=None, levels=UU.FIT_LEVELS):
        seen.append((tracker, run[1].video_id, [v.video_id for v in run[2]]))
        return UU.CovarianceCalibration(4.0, 0.0, 1.0, 0.0, info={"frames": 1, "validation_video": run[1].video_id})

    monkeypatch.setattr(UU, "fit_validation_calibration", fake_val_fit)
    monkeypatch.setattr(UU, "fit_covariance_calibration", lambda *a, **k: pytest.fail("no calibration pairs"))
    ds = load_dataset(tiny_dataset)
    ev = P.evaluate_lovo(ds, ["posenet"], ["smoother"], fold_localizer=Folds(), verify=False, odometry=False)
    assert seen == [("smoother", 2, [1]), ("smoother", 2, [0]), ("smoother", 1, [0])]
    r = ev.get("posenet+smoother", 0)
    assert r.trajectory.cov[:, 0, 0] == pytest.approx(4.0 * r.raw_trajectory.cov[:, 0, 0])


def test_reports_have_the_coverage_table_and_the_reliability_plot(tiny_dataset, fake_store, tmp_path):
    from carttrack.reports import coverage_csv_text, coverage_markdown, write_reports
    P = fake_store
    ev = P.evaluate_lovo(load_dataset(tiny_dataset), ["cnn"], ["none", "ukf"], fold_localizer=FakeLocalization(),
                         verify=False, odometry=False, calibrate_covariance=False)
    md = coverage_markdown(ev)
    assert "| all | cnn+ukf | 36 |" in md and "pos 95 %" in md and "| cnn |" not in md
    assert coverage_csv_text(ev).splitlines()[0].startswith("stage,video,method,calibrated,frames,pos_cover_68")
    paths = write_reports(ev, tmp_path / "e", None, "# t\n")
    assert paths["reliability"].stat().st_size > 1000 and paths["coverage_csv"].is_file()
    assert "## Uncertainty: coverage" in paths["markdown"].read_text()


# --- the command line -----------------------------------------------------------------

def test_run_prints_the_covariance_calibration_and_the_flag_turns_it_off(tmp_path, tiny_dataset, capsys):
    from carttrack.cli import main
    common = ["run", "1", "--data", str(tiny_dataset), "--tracker", "ukf", "--cache", str(tmp_path / "c"),
              "--no-progress"]
    assert main(common + ["--out", str(tmp_path / "a.csv"), "--plot", str(tmp_path / "a.png")]) == 0
    out = capsys.readouterr().out
    # two reference videos of 12 frames: too few frames to fit, said so (identity)
    assert "covariance calibration: not calibrated (too few reference frames (24 < 50))" in out
    assert "uncertainty: 95 % ellipse covers" in out and (tmp_path / "a.png").stat().st_size > 1000
    assert main(common + ["--out", str(tmp_path / "b.csv"), "--no-calibrate-covariance"]) == 0
    out = capsys.readouterr().out
    assert "covariance calibration: off (--no-calibrate-covariance)" in out
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()  # identity: same file


def test_the_flag_exists_where_it_acts_only(tmp_path, capsys):
    from carttrack.cli import build_parser
    ap = build_parser()
    assert ap.parse_args(["evaluate", "--no-calibrate-covariance"]).no_calibrate_covariance
    assert ap.parse_args(["run", "3", "--no-calibrate-covariance"]).no_calibrate_covariance
    for argv in (["map", "build", "--out", "m.ctmap", "--no-calibrate-covariance"],
                 ["smooth", "in.csv", "--out", "o.csv", "--no-calibrate-covariance"]):
        with pytest.raises(SystemExit):
            ap.parse_args(argv)
    assert "unrecognized arguments: --no-calibrate-covariance" in capsys.readouterr().err


def test_plot_draws_95_percent_ellipses(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    from carttrack.plot import plot_reliability, plot_trajectory
    n = 61
    cov = _cov3(np.tile(np.diag([1.0, 0.25]), (n, 1, 1)), np.full(n, 0.01))
    traj = _traj(np.zeros((n, 2)), np.zeros(n), cov)
    fig, ax = plt.subplots()
    plot_trajectory(ax, traj, ellipses_every=30)
    es = [p for p in ax.patches if isinstance(p, Ellipse)]
    assert len(es) == 3
    k = np.sqrt(-2 * np.log(0.05))  # chi2(2) 95 %: semi-axis k * sigma
    assert sorted([es[0].width, es[0].height]) == pytest.approx([2 * k * 0.5, 2 * k * 1.0])
    plot_reliability(ax, {"a": [(0.5, 0.4), (0.95, 0.9)], "a (raw)": [(0.5, 0.2), (0.95, 0.5)]})
    plt.close(fig)


# --- the position scale by disagreement with the measurements --------------------------

def _meas_at(names, pos_m_cands, valid=None):
    n, k = pos_m_cands.shape[:2]
    return Measurements(tuple(names), np.arange(n) / 3.0, pos_m_cands, np.zeros((n, k)), np.ones((n, k)),
                        np.ones((n, k), bool) if valid is None else valid, source="test")


def test_disagreement_is_the_windowed_median_distance_to_the_nearest_candidate():
    n = 12
    traj = _traj(np.zeros((n, 2)), np.zeros(n), _cov3(np.tile(np.eye(2), (n, 1, 1)), np.ones(n)))
    cands = np.zeros((n, 2, 2))
    cands[:, 0, 0] = np.arange(n, dtype=float)      # candidate 0: i m away
    cands[:, 1, 1] = 5.0                            # candidate 1: 5 m away
    cands[3, 1, 1] = 0.5                            # ... but 0.5 m at frame 3, where it is padding
    valid = np.ones((n, 2), bool)
    valid[3, 1] = False
    meas = _meas_at(traj.names, cands, valid)
    raw = np.minimum(np.arange(n, dtype=float), 5.0)
    padded = np.concatenate([[raw[0]] * 3, raw, [raw[-1]] * 3])   # the window repeats the end frames
    want = np.array([np.median(padded[i:i + 7]) for i in range(n)])
    assert np.allclose(U.disagreement_m(traj, meas), want)
    with pytest.raises(ValueError, match="not of the same frames"):
        U.disagreement_m(traj, _meas_at(traj.names[:-1], cands[:-1]))


def _hetero_run(rng, n=1500, bad_every=5, stretch=30):
    """A run whose stated std is 0.1 m everywhere, but the errors are 0.2 m where the track
    sits on its candidates and 1.0 m in stretches where it is 2-4 m from all of them."""
    truth = np.cumsum(rng.normal(0, 0.1, (n, 2)), 0)
    bad = (np.arange(n) // stretch) % bad_every == 0
    err = rng.standard_normal((n, 2)) * np.where(bad, 1.0, 0.2)[:, None]
    track = truth + err
    ang = rng.uniform(-np.pi, np.pi, n)
    r = np.where(bad, rng.uniform(2, 4, n), rng.uniform(0.02, 0.1, n))
    cands = (track + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1))[:, None, :]
    names = tuple(f"f{i}" for i in range(n))
    traj = Trajectory(names, np.arange(n) / 3.0, track, np.zeros(n), _cov3(np.tile(0.01 * np.eye(2), (n, 1, 1)),
                                                                            np.ones(n)))
    return traj, _Video(0, truth, np.zeros(n)), _meas_at(names, cands), bad


def test_calibration_by_disagreement_widens_the_stretches_off_the_candidates():
    rng = np.random.default_rng(11)
    runs = [_hetero_run(rng) for _ in range(3)]
    cal = U.fit_from_runs([r[:3] for r in runs])
    assert cal.binned and cal.info["pos_bins"] >= 2
    assert cal.info["pos_bins_inner_loss"]["1"] > cal.info["pos_bins_inner_loss"][str(cal.info["pos_bins"])]
    one = U.fit_from_runs([r[:2] for r in runs])        # without the measurements: one scale
    assert not one.binned
    traj, video, meas, bad = _hetero_run(rng)            # fresh draws
    out = cal.apply(traj, meas)
    n = U.position_nees(traj.pos_m - video.pos_m, out.cov[:, :2, :2])
    for m in (bad, ~bad):                                # nominal on both kinds of frames
        assert U.coverage(n[m], 0.95, 2) == pytest.approx(0.95, abs=0.03)
        assert U.coverage(n[m], 0.68, 2) == pytest.approx(0.68, abs=0.05)
    flat = U.position_nees(traj.pos_m - video.pos_m, one.apply(traj).cov[:, :2, :2])
    assert U.coverage(flat[bad], 0.95, 2) < 0.85 and U.coverage(flat[~bad], 0.95, 2) > 0.99  # one scale cannot
    assert out.cov[bad, 0, 0].min() > 10 * out.cov[~bad, 0, 0].max()
    with pytest.raises(ValueError, match="pass them"):
        cal.apply(traj)
    assert "by disagreement (bins at" in cal.summary()


def test_binned_calibration_checks_its_bins_and_reads_back_from_the_disk(tmp_path):
    import json
    for kw in ({"pos_bin_edges_m": (1.0,), "pos_bin_scales": (1.0,)}, {"pos_bin_edges_m": (1.0,)},
               {"pos_bin_edges_m": (2.0, 1.0), "pos_bin_scales": (1.0, 2.0, 3.0)},
               {"pos_bin_edges_m": (1.0,), "pos_bin_scales": (1.0, 0.0)}):
        with pytest.raises(ValueError, match="bin"):
            U.CovarianceCalibration(**kw)
    cal = U.CovarianceCalibration(1.0, 0.05, 2.0, 0.01, (0.1, 0.5), (2.0, 4.0, 9.0))
    assert np.allclose(cal.pos_scales(np.array([0.0, 0.1, 0.3, 0.5, 7.0, np.inf]), 6), [2, 2, 4, 4, 9, 9])
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"params": cal.params(), "info": {}}))
    assert U._read(p) == cal
    assert U._read(p).params() == cal.params()


def test_validation_calibration_tracks_the_validation_video_against_the_training_videos(fake_tracker, tmp_path):
    """A regressor's one free run: its validation video, tracked in a context whose map holds the training
    videos only and no calibration pairs; fitted like a reference run (errors 2x the stated std), cached."""
    rng = np.random.default_rng(6)
    (val_meas, val), (_, t1), (_, t2) = _pair(rng, 4), _pair(rng, 0), _pair(rng, 1)
    ctx = StoreContext(np.zeros((0, 2)), np.zeros(0), [], None, 0)
    cal = U.fit_validation_calibration("smoother", ctx, (val_meas, val, [t1, t2]), tmp_path)
    (tracked, calib, n_map), = fake_tracker
    assert tracked == "fake4" and calib == [] and n_map == 800  # the training videos' poses only
    stated = _cov3(0.04 * np.eye(2)[None], np.full(1, 0.02 ** 2))
    assert cal.apply_cov(stated)[0, 0, 0] == pytest.approx(4 * 0.04, rel=0.25)
    assert cal.info["validation_video"] == 4 and "the validation video 4" in cal.summary()
    U._CACHE.clear()
    again = U.fit_validation_calibration("smoother", ctx, (val_meas, val, [t1, t2]), tmp_path)  # from the disk
    assert len(fake_tracker) == 1 and again.params() == cal.params()
    assert len(list((tmp_path / "covariance").glob("smoother-validation-*.json"))) == 1
    # calibrate_trajectory takes it only where the context has no calibration pairs
    traj = _FakeTracker(ctx).track(val_meas)
    raw, out, used = U.calibrate_trajectory("smoother", ctx, traj, tmp_path, val_meas,
                                            lambda: (val_meas, val, [t1, t2]))
    assert raw is traj and used.params() == cal.params() and out.cov[0, 0, 0] > traj.cov[0, 0, 0]
    # with calibration pairs the pairs' fit is used and the validation run is never made
    pairs = StoreContext(np.zeros((0, 2)), np.zeros(0), [_pair(rng, 7), _pair(rng, 8)], None, 0)
    _, _, by_pairs = U.calibrate_trajectory("smoother", pairs, traj, tmp_path, val_meas,
                                            lambda: pytest.fail("validation run made"))
    assert by_pairs.info["pairs"] == 2 and "validation_video" not in by_pairs.info
    unlabelled = _Video(4, val.pos_m, val.heading_rad)
    unlabelled.labelled = False
    assert "no labelled" in U.fit_validation_calibration("smoother", ctx, (val_meas, unlabelled, [t1]),
                                                         tmp_path).info["reason"]
