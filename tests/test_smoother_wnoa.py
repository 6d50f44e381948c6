"""The smoother's constant-velocity motion prior (``smoother.motion_prior = "wnoa"``: a
velocity state per frame, ``gtsam.WnoaMotionFactorPose2``), on closed-form synthetic
tracks: a straight constant-speed track and a turn at constant speed and turn rate are
exact solutions of the prior (noise-free candidates give the track back, ends included),
a stop is not; with noisy candidates the ends are not pulled inward."""
from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from carttrack.config import load_config
from carttrack.errors import ConfigError
from carttrack.measurement import Measurements
from carttrack.odometry import Odometry
from carttrack.trackers import StoreContext, make_tracker
from carttrack.trackers.factor_graph import elimination_ordering, velocities_of, velocity_key

SPEED_MPS = 0.9  # 0.3 m per frame at 3 fps
TURN_RADIUS_M = 6.0


def shaped(kind: str, n: int, seed: int, k: int = 5, noise_m: float = 0.3, noise_deg: float = 5.0):
    """Measurements of a cart at 0.9 m/s, 3 fps: ``straight`` along x, ``turn`` on a
    circle of 6 m (constant turn rate 0.15 rad/s), ``stop`` straight with a 20 s stop
    (frames 45-104); ``k`` candidates per frame with Gaussian noise. Returns the
    measurements, the true positions (N, 2) and headings (N,)."""
    t = np.arange(n) / 3.0
    if kind == "straight":
        xy, h = np.c_[0.3 * np.arange(n), np.zeros(n)], np.zeros(n)
    elif kind == "turn":
        ang = 0.3 * np.arange(n) / TURN_RADIUS_M - math.pi / 2
        xy, h = np.c_[TURN_RADIUS_M * np.cos(ang), TURN_RADIUS_M + TURN_RADIUS_M * np.sin(ang)], ang + math.pi / 2
    else:
        v = np.r_[np.full(45, 0.3), np.zeros(60), np.full(n - 105, 0.3)]
        xy, h = np.c_[np.cumsum(v) - v[0], np.zeros(n)], np.zeros(n)
    rng = np.random.default_rng(seed)
    pos = xy[:, None, :] + noise_m * rng.standard_normal((n, k, 2))
    head = h[:, None] + math.radians(noise_deg) * rng.standard_normal((n, k))
    score = np.sort(0.92 + 0.005 * rng.standard_normal((n, k)), axis=1)[:, ::-1]
    meas = Measurements(tuple(f"f{i}" for i in range(n)), t, pos, head, score, np.ones((n, k), bool), source="t")
    return meas, xy, h


def context(tmp_path, text: str) -> StoreContext:
    p = tmp_path / f"smoother_{abs(hash(text))}.toml"
    p.write_text(text)
    return StoreContext(np.zeros((0, 2)), np.zeros(0), [], p, 0)


WNOA = '[smoother]\nmotion_prior = "wnoa"\n'


def test_config_choice_and_rules(tmp_path):
    assert load_config("smoother").smoother.motion_prior == "between"  # the default is unchanged
    assert load_config("smoother", context(tmp_path, WNOA).config_path).smoother.motion_prior == "wnoa"
    p = tmp_path / "bad.toml"
    p.write_text('[smoother]\nmotion_prior = "spline"\n')
    with pytest.raises(ConfigError, match="motion_prior"):
        load_config("smoother", p)
    p.write_text('[smoother]\ncv_accel_sigma_mps2 = -1.0\n')
    with pytest.raises(ConfigError, match="cv_accel_sigma_mps2"):
        load_config("smoother", p)
    p.write_text('[smoother]\ncv_accel_sigma = 1.0\n')  # unknown key
    with pytest.raises(ConfigError, match="cv_accel_sigma"):
        load_config("smoother", p)


def test_fixedlag_rejects_the_constant_velocity_prior(tmp_path):
    """One line naming the file and the key (``make_tracker``), and the tracker itself
    refuses a config it would otherwise ignore."""
    ctx = context(tmp_path, WNOA)
    with pytest.raises(ConfigError, match=r"smoother_\d+\.toml: key 'smoother.motion_prior' .*fixedlag") as e:
        make_tracker("fixedlag", ctx)
    assert "\n" not in str(e.value)
    from carttrack.trackers.fixedlag import FixedLagSmootherTracker
    with pytest.raises(ConfigError, match="fixedlag.*motion_prior"):
        FixedLagSmootherTracker(load_config("fixedlag", ctx.config_path), None, None)


@pytest.mark.parametrize("kind", ["straight", "turn"])
def test_constant_velocity_tracks_are_exact(kind, tmp_path):
    """Noise-free candidates (one per frame) of a constant twist: the prior's error is 0
    there, so the smoother returns the track at every frame, the first and last
    included, and the velocity states are the twist (0.9 m/s ahead, 0 sideways, the
    turn rate). The zero-mean between factor pulls both ends by more than a metre on the
    same input (the pull this prior removes)."""
    n = 150
    meas, xy, h = shaped(kind, n, 0, k=1, noise_m=0.0, noise_deg=0.0)
    tr = make_tracker("smoother", context(tmp_path, WNOA))
    e = np.hypot(*(tr.track(meas).pos_m - xy).T)
    assert e.max() < 1e-3, e.max()
    terms = tr.model.prepare(meas)
    r = tr.smooth(meas, terms, np.column_stack([xy, h]) + [0.2, -0.1, 0.02])
    vel = velocities_of(r.values, n)
    rate = SPEED_MPS / TURN_RADIUS_M if kind == "turn" else 0.0
    np.testing.assert_allclose(vel, np.tile([SPEED_MPS, 0.0, rate], (n, 1)), atol=1e-3)
    zero = make_tracker("smoother", context(tmp_path, "[smoother]\nspeed_mean = false\n"))
    e0 = np.hypot(*(zero.track(meas).pos_m - xy).T)
    assert min(e0[0], e0[-1]) > 1.0  # the test sees the pull when it is there


def test_a_stop_is_held(tmp_path):
    """A stop of 20 s is not constant velocity: noise-free candidates are followed within
    0.6 m at the two kinks (measured 0.54 m with the default noise of 0.15 m/s^2/sqrt(Hz):
    the prior overshoots an abrupt stop; the blind between factor 0.26 m), the ends
    exactly, and the standing frames' forward speed is about 0."""
    n = 150
    meas, xy, h = shaped("stop", n, 0, k=1, noise_m=0.0, noise_deg=0.0)
    tr = make_tracker("smoother", context(tmp_path, WNOA))
    e = np.hypot(*(tr.track(meas).pos_m - xy).T)
    assert e.max() < 0.6 and e[0] < 1e-3 and e[-1] < 1e-3, (e.max(), e[0], e[-1])
    r = tr.smooth(meas, tr.model.prepare(meas), np.column_stack([xy, h]))
    vel = velocities_of(r.values, n)
    assert np.abs(vel[60:90, 0]).max() < 0.05 and np.abs(vel[:30, 0] - SPEED_MPS).max() < 0.05


@pytest.mark.parametrize("kind", ["straight", "turn", "stop"])
def test_no_pull_at_the_ends_with_noise(kind, tmp_path):
    """Five candidates per frame, 0.3 m / 5 deg noise, 4 seeds: the ends are not biased
    along the track (the signed along-track error of the first and last 10 frames, mean
    over the seeds: measured <= 0.018 m over 8 seeds, against +-0.7 m inward for the
    zero-mean between factor), and the first and last 10 frames are within 1.7x the
    middle's mean error. Not 1.5x: measured over 8 seeds 1.56x straight, 1.52x turn,
    0.64x with the stop; seen from one side only, a constant-velocity fit's ends have
    the variance of an extrapolation (0.062 m straight, against 0.075 m for the default
    between factor, whose middle is worse: 0.053 m against 0.040 m)."""
    n = 150
    tr = make_tracker("smoother", context(tmp_path, WNOA))
    err, along = [], []
    for seed in range(4):
        meas, xy, h = shaped(kind, n, seed)
        d = tr.track(meas).pos_m - xy
        err.append(np.hypot(*d.T))
        along.append(np.cos(h) * d[:, 0] + np.sin(h) * d[:, 1])
    e, a = np.mean(err, axis=0), np.mean(along, axis=0)
    mid = e[10:-10].mean()
    assert np.r_[e[:10], e[-10:]].mean() <= 1.7 * mid, (kind, np.r_[e[:10], e[-10:]].mean(), mid)
    assert abs(a[:10].mean()) < 0.05 and abs(a[-10:].mean()) < 0.05, (a[:10].mean(), a[-10:].mean())


def _odometry(xy, h, seed: int) -> Odometry:
    """Heading change (0.5 deg) and direction (5 deg) per step, from the true track."""
    rng = np.random.default_rng(seed)
    n = len(h)
    od = Odometry.empty(n, "sim")
    dth, sth, dr, sdr = od.dtheta_rad.copy(), od.sigma_theta_rad.copy(), od.dir_rad.copy(), od.sigma_dir_rad.copy()
    for i in range(1, n):
        d = xy[i] - xy[i - 1]
        c, s = math.cos(h[i - 1]), math.sin(h[i - 1])
        dth[i], sth[i] = h[i] - h[i - 1] + math.radians(0.5) * rng.standard_normal(), math.radians(0.5)
        if math.hypot(*d) >= 0.05:
            dr[i] = math.atan2(-s * d[0] + c * d[1], c * d[0] + s * d[1]) + math.radians(5) * rng.standard_normal()
            sdr[i] = math.radians(5)
    return Odometry(dth, sth, od.dpos_m, od.sigma_xy_m, dr, sdr, "sim")


def test_the_odometry_factors_stay_and_gaps_unlink_the_velocities(tmp_path):
    """With the prior, the graph keeps one odometry factor per odometry step (measured
    rotation and direction), one WNOA factor per coherent step, and the blind between
    factor only on the gaps; a frame between two gaps is well-posed (weak prior on its
    velocity); covariances are finite and positive definite."""
    n = 60
    meas, xy, h = shaped("straight", n, 1)
    t = meas.t_s.copy()
    t[30:] += 30.0  # a 30 s gap before frame 30
    t[31:] += 30.0  # and another before frame 31: frame 30 is linked to nobody
    meas = dataclasses.replace(meas, t_s=t, odometry=_odometry(xy, h, 1))
    tr = make_tracker("smoother", context(tmp_path, WNOA))
    terms = tr.model.prepare(meas)
    fac = tr.factors(meas, terms)
    g = fac.motion_graph(None)
    kinds = [type(g.at(i)).__name__ for i in range(g.size())]
    n_odo = sum(s is not None for s in fac.steps)
    assert n_odo > 50
    assert kinds.count("WnoaMotionFactorPose2") == n - 1 - 2
    assert kinds.count("BetweenFactorPose2") == n_odo + 2  # odometry + the two gap steps
    assert kinds.count("PriorFactorVector") == n
    out = tr.track(meas)
    assert np.isfinite(out.pos_m).all() and np.all(np.linalg.eigvalsh(out.cov) > 0)
    assert np.hypot(*(out.pos_m - xy).T).mean() < 0.3


def test_ordering_holds_every_velocity_after_its_pose():
    for chain_max in (None, 0):  # frame order, and the nested dissection of long sequences
        o = elimination_ordering(9, chain_max=chain_max, velocities=True)
        keys = [o.at(i) for i in range(o.size())]
        assert sorted(keys[0::2]) == list(range(9))
        assert keys[1::2] == [velocity_key(k) for k in keys[0::2]]
        assert velocity_key(3) == gtsam.symbol("v", 3)


def test_deterministic(tmp_path):
    meas, xy, h = shaped("turn", 80, 3)
    meas = dataclasses.replace(meas, odometry=_odometry(xy, h, 3))
    a = make_tracker("smoother", context(tmp_path, WNOA)).track(meas)
    b = make_tracker("smoother", context(tmp_path, WNOA)).track(meas)
    assert np.array_equal(a.pos_m, b.pos_m) and np.array_equal(a.heading_rad, b.heading_rad)
    assert np.array_equal(a.cov, b.cov)
