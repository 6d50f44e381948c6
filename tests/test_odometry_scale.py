"""The metric step of the visual odometry (carttrack/geometry/odometry.py, "Metric step"):
closed-form checks of the floor-plane fit on synthetic plane-induced views with a known
camera height and pitch, the height's least squares, the steps' metric classes, the
config keys, and an end-to-end run on frames rendered from the synthetic store."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from carttrack.config import OdometryConfig, OdometrySection, load_config
from carttrack.errors import ConfigError
from carttrack.geometry.camera import PinholeCamera, raw_yaw_rad
from carttrack.geometry.floor import floor_basis, floor_displacement, trimmed_height
from carttrack.geometry.odometry import (EMPTY, FULL, R_FEW_INLIERS, R_FULL, R_NO_PARALLAX, R_STATIC, ROTATION, S_FEW_FLOOR, S_FLOOR,
                                         S_NO_STEP, S_OFF, S_STANDING, S_UNCALIBRATED, OdometryCalibration, ScaleCalibration,
                                         SigmaModel, VisualOdometry)

CAM = PinholeCamera(focal_px=140.0)


def camera_rotation(heading_rad: float, pitch_rad: float) -> np.ndarray:
    """Rows: the camera axes (x right, y down, z forward) in a right-handed floor frame
    (z up) of a camera facing ``heading_rad``, pitched down by ``pitch_rad``."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    fwd, left, up = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    z = cp * fwd - sp * up           # the optical axis, tilted down
    y = -(cp * up + sp * fwd)        # image down
    x = np.cross(y, z)               # right
    assert np.allclose(x, -left)
    return np.array([x, y, z])


def views(height_m, pitch_rad, dtheta_rad, d_fwd_m, d_left_m, n_floor=60, n_wall=0, noise_px=0.0, seed=0):
    """Matched normalised rays (m, 3) of floor points (and ``n_wall`` points on a wall,
    not on the floor) seen from two cart poses: the first at the origin facing +x, the
    second moved by (d_fwd, d_left) in the first's frame and turned by ``dtheta``; and the
    raw yaw of the pair as the essential matrix would give it."""
    rng = np.random.default_rng(seed)
    C1 = np.array([0.0, 0.0, height_m])
    C2 = np.array([d_fwd_m, d_left_m, height_m])
    R1, R2 = camera_rotation(0.0, pitch_rad), camera_rotation(dtheta_rad, pitch_rad)
    pts = np.column_stack([rng.uniform(1.0, 4.0, n_floor), rng.uniform(-1.5, 1.5, n_floor), np.zeros(n_floor)])
    if n_wall:
        pts = np.vstack([pts, np.column_stack([np.full(n_wall, 2.5), rng.uniform(-1.5, 1.5, n_wall),
                                               rng.uniform(0.3, 0.6, n_wall)])])

    def project(R, C):
        X = (pts - C) @ R.T
        x = X / X[:, 2:3]
        return x + np.column_stack([rng.normal(0, noise_px / CAM.focal_px, (len(x), 2)), np.zeros(len(x))])

    xr, xq = project(R1, C1), project(R2, C2)
    R_rel = R2 @ R1.T  # X_q = R_rel X_r + t
    return xr, xq, raw_yaw_rad(R_rel)


@pytest.mark.parametrize("height,pitch_deg,dtheta_deg,fwd,left", [
    (0.65, 0.0, 0.0, 0.20, 0.0), (0.65, -2.0, 3.0, 0.18, 0.02), (1.0, 4.0, -5.0, 0.25, -0.03),
    (0.8, 2.0, 1.5, -0.10, 0.01), (0.65, -3.0, 2.0, 0.0, 0.0)])
def test_plane_induced_views_give_the_metric_step(height, pitch_deg, dtheta_deg, fwd, left):
    """Closed form: noise-free floor points of a known height and pitch, the raw yaw of the
    true rotation: the fit times the height is the displacement (forward, left), exactly."""
    pitch = math.radians(pitch_deg)
    xr, xq, yaw = views(height, pitch, math.radians(dtheta_deg), fwd, left)
    f, r, inl = floor_displacement(xr, xq, yaw, pitch, 1.0 / CAM.focal_px, 0.05)
    assert inl >= 40
    # lateral_sign -1 (a right-handed floor frame): left = -right
    assert height * f == pytest.approx(fwd, abs=1e-9)
    assert -height * r == pytest.approx(left, abs=1e-9)


def test_floor_fit_ignores_points_off_the_floor_and_survives_noise():
    pitch = math.radians(1.0)
    xr, xq, yaw = views(0.7, pitch, math.radians(2.0), 0.2, 0.01, n_floor=40, n_wall=25, noise_px=0.3, seed=3)
    f, r, inl = floor_displacement(xr, xq, yaw, pitch, 1.5 / CAM.focal_px, 0.05)
    assert 0.7 * f == pytest.approx(0.2, abs=0.01)
    assert -0.7 * r == pytest.approx(0.01, abs=0.01)
    assert 30 <= inl <= 50  # the floor points, and at most a few of the 25 wall points (those near the floor)
    # a wrong height scales the step: the height is the one metric unknown
    assert 0.35 * f == pytest.approx(0.1, abs=0.005)


def test_floor_fit_without_floor_points_has_no_step():
    xr, xq, yaw = views(0.7, 0.0, 0.0, 0.2, 0.0, n_floor=40)
    above = xr.copy()
    above[:, 1] = -np.abs(above[:, 1])  # every match above the optical axis
    f, r, inl = floor_displacement(above, xq, yaw, 0.0, 1.0 / CAM.focal_px, 0.05)
    assert math.isnan(f) and math.isnan(r) and inl < 2


def test_floor_basis_is_orthonormal_and_pitch_tilts_the_normal():
    for p in (-0.1, 0.0, 0.07):
        n, fwd, right = floor_basis(p)
        M = np.array([n, fwd, right])
        assert np.allclose(M @ M.T, np.eye(3))
        assert n[2] == pytest.approx(math.sin(p))  # looking down: the floor normal leans forward
        assert np.allclose(np.cross(n, fwd), right)


def test_trimmed_height_is_least_squares_without_the_outliers():
    rng = np.random.default_rng(1)
    raw = rng.uniform(0.1, 0.5, 300)
    lab = 0.65 * raw + rng.normal(0, 0.005, 300)
    assert trimmed_height(raw, lab) == pytest.approx(np.sum(raw * lab) / np.sum(raw ** 2), abs=1e-3)
    lab_bad = lab.copy()
    lab_bad[:20] = 2.0  # failed fits / jumps
    assert trimmed_height(raw, lab_bad) == pytest.approx(0.65, abs=0.005)
    assert math.isnan(trimmed_height(raw[:1], lab[:1]))


def test_metric_steps_classes_and_sigmas():
    vo = VisualOdometry(OdometryConfig(odometry=OdometrySection(metric_step=True, floor_min_inliers=8)))
    scale = ScaleCalibration(0.6, 0.0, SigmaModel((0.1, 0.3), (0.01, 0.04), 0.005), SigmaModel((0.0,), (0.004,), 0.001))
    kind = np.array([FULL, FULL, ROTATION, EMPTY, ROTATION])
    reason = np.array([R_FULL, R_FULL, R_STATIC, R_FEW_INLIERS, R_NO_PARALLAX])
    floor = np.array([[0.3, 0.01], [0.3, 0.0], [np.nan, np.nan], [0.2, 0.0], [0.01, 0.0]])
    inl = np.array([25, 3, 0, 30, 100])
    dpos, sig, why = vo.metric_steps(kind, reason, floor, inl, scale)
    assert why.tolist() == [S_FLOOR, S_FEW_FLOOR, S_STANDING, S_NO_STEP, S_FLOOR]
    assert np.allclose(dpos[0], [0.18, 0.006]) and np.allclose(dpos[2], 0.0)
    assert sig[0] == pytest.approx(0.01 + (0.04 - 0.01) * (1 / 5 - 0.1) / 0.2) and sig[2] == pytest.approx(0.004)
    assert np.isnan(dpos[[1, 3]]).all() and np.isnan(sig[[1, 3]]).all()
    off = VisualOdometry(OdometryConfig(odometry=OdometrySection(metric_step=False))).metric_steps(
        kind, reason, floor, inl, scale)
    assert np.isnan(off[0]).all() and (off[2] == S_OFF).all()


def test_calibration_json_round_trip_keeps_the_scale():
    s = SigmaModel((0.0,), (0.01,), 0.001)
    cal = OdometryCalibration(s, s, s, {"a": 1}, ScaleCalibration(0.64, -0.035, SigmaModel((0.1, 0.3), (0.01, 0.03), 0.005), s))
    back = OdometryCalibration.from_json(cal.to_json())
    assert back == cal
    assert OdometryCalibration.from_json(replace(cal, scale=None).to_json()).scale is None


def test_metric_config_keys_are_checked(tmp_path):
    p = tmp_path / "o.toml"
    p.write_text("[odometry]\nmetric_step = true\npitch_min_deg = 5.0\npitch_max_deg = 2.0\n")
    with pytest.raises(ConfigError, match="pitch_min_deg"):
        load_config("odometry", p)
    p.write_text("[odometry]\nmetric_step = 1\n")
    with pytest.raises(ConfigError, match="metric_step"):
        load_config("odometry", p)
    p.write_text("[odometry]\nfloor_min_inliers = 1\n")
    with pytest.raises(ConfigError, match="floor_min_inliers"):
        load_config("odometry", p)
    p.write_text("[odometry]\nmetric_step = true\npitch_step_deg = 0.5\n")
    vo = VisualOdometry(load_config("odometry", p))
    grid = np.degrees(vo.pitch_grid_rad())
    assert grid[0] == pytest.approx(-4.0) and grid[-1] == pytest.approx(6.0) and len(grid) == 21


from test_odometry_visual import scene, small_config  # noqa: E402,F401 - the rendered drives (a fixture)


def test_metric_step_falls_back_where_the_floor_is_not_seen(scene, tmp_path, caplog):  # noqa: F811
    """End to end on frames rendered from the synthetic store: its floor is a plain tile
    grid, the 300 strongest SIFT keypoints lie on the shelves (3-5 floor points a step),
    so the scale cannot be calibrated: the steps say so and carry no displacement (the
    trackers keep the motion model's speed); rotation and direction are unchanged. The
    metric geometry itself is checked in closed form above."""
    _, ref, query = scene
    vo = VisualOdometry(small_config(), tmp_path)  # metric_step on: the default
    assert vo.cfg.odometry.metric_step
    cal = vo.calibration(ref, vo.camera(ref))
    assert cal.scale is None and "too few" in cal.info["scale"]["reason"]
    assert "scale not calibrated" in caplog.text
    st = vo.steps(query, ref)
    assert (st.scale_reason[st.kind != EMPTY] == S_UNCALIBRATED).all()
    assert not st.odometry().has_displacement.any()
    off = VisualOdometry(small_config(metric_step=False), tmp_path).steps(query, ref)
    assert (off.scale_reason[off.kind != EMPTY] == S_OFF).all()
    assert np.array_equal(off.dtheta_rad, st.dtheta_rad, equal_nan=True)
    assert np.array_equal(off.dir_rad, st.dir_rad, equal_nan=True)


def test_a_calibrated_visual_displacement_gets_no_second_label_jitter():
    """The visual metric step's sigma is calibrated against the labelled steps, so it holds
    the labels' jitter already: the smoothers add ``jitter_sigma_m`` only to the
    displacements of other sources (a smooth CSV's wheel odometry); the filters (particle
    filter, UKF) add it to every displacement (measured better for them)."""
    from carttrack.config import MotionConfig
    from carttrack.odometry import Odometry
    from carttrack.trackers.motion import CartMotionModel, odometry_steps
    n = 3
    nan = np.full(n, np.nan)
    dpos = np.array([[np.nan, np.nan], [0.2, 0.01], [0.0, 0.0]])
    sig = np.array([np.nan, 0.02, 0.005])
    vis = odometry_steps(Odometry(nan, nan, dpos, sig, nan, nan, "visual", xy_sigma_holds_jitter=True), n)
    ext = odometry_steps(Odometry(nan, nan, dpos, sig, nan, nan, "file:odo.csv"), n)
    assert vis[1].xy_holds_jitter and not ext[1].xy_holds_jitter
    # the flag is the measurement's, not its source's name: a user's labelled-calibrated sigma may say so
    own = odometry_steps(Odometry(nan, nan, dpos, sig, nan, nan, "file:odo.csv", xy_sigma_holds_jitter=True), n)
    assert own[1].xy_holds_jitter
    assert not Odometry(nan, nan, dpos, sig, nan, nan, "visual").xy_sigma_holds_jitter
    cfg = replace(MotionConfig(), odometry_outlier_prob=0.0)
    mm = CartMotionModel(cfg, math.radians(0.5))
    dt = 1.0 / 3.0
    _, cov_v = mm.odometry_between(dt, vis[1])
    _, cov_e = mm.odometry_between(dt, ext[1])
    assert cov_v[0, 0] == pytest.approx(0.02 ** 2) and cov_v[1, 1] == pytest.approx(0.02 ** 2)
    assert cov_e[0, 0] == pytest.approx(0.02 ** 2 + cfg.jitter_sigma_m ** 2)
    for steps in (vis, ext):
        assert mm.ukf_process_cov(dt, steps[1])[0, 0] == pytest.approx(0.02 ** 2 + cfg.jitter_sigma_m ** 2)
    # the particle filter: the spread of the propagated particles about the measured (standing) step
    rng = np.random.default_rng(0)
    for steps, extra in ((vis, cfg.jitter_sigma_m), (ext, cfg.jitter_sigma_m)):
        st = np.zeros((20000, 4))
        mm.propagate(st, dt, rng, steps[2])
        spread = st[:, :2].std(axis=0)
        assert np.allclose(spread, math.hypot(0.005, extra), rtol=0.05), (spread, extra)
