"""Visual odometry between consecutive frames (carttrack/geometry/odometry.py) on frames
rendered from the synthetic store: the camera and the sigmas are calibrated on rendered
reference drives, the query is another rendered drive with known poses."""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from carttrack.angles import wrap_rad
from carttrack.config import (CameraSection, OdometryConfig, OdometrySection, default_config_path, load_config)
from carttrack.data import FRAME_RATE_HZ, Video
from carttrack.errors import ConfigError
from carttrack.geometry.odometry import (EMPTY, FULL, R_FEW_MATCHES, R_FIRST, R_GAP, R_STATIC, ROTATION,
                                         VisualOdometry, fit_sigma)
from carttrack.odometry import Odometry
from carttrack.synthetic import SyntheticConfig, is_free, render_view

STORE = SyntheticConfig("small")
X0, Y0 = -5.5, -2.6   # the start of a straight aisle of the small store, running along +y
STEP_FRAMES = 20      # 1/3 s between frames at 60 Hz


def write_video(folder: Path, vid: int, poses: np.ndarray, frames: np.ndarray | None = None,
                grey: tuple[int, ...] = ()) -> Video:
    """Render ``poses`` (n, 3) as the frames of video ``vid``; frames in ``grey`` flat grey."""
    folder.mkdir(parents=True, exist_ok=True)
    n = len(poses)
    frames = np.arange(n) * STEP_FRAMES + 1000 if frames is None else np.asarray(frames)
    names, paths = [], []
    for i, (x, y, h) in enumerate(poses):
        assert is_free(x, y, 0.2), (x, y)
        name = f"{vid}L{int(frames[i]):06d}.jpg"
        img = np.full((144, 256, 3), 128, np.uint8) if i in grey else \
            render_view(STORE, x, y, h, video=vid, frame=int(frames[i]))
        cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        names.append(name)
        paths.append(folder / name)
    return Video(vid, names, frames.astype(np.int64), paths, poses[:, :2].copy(), wrap_rad(poses[:, 2]))


def drive(n: int, dh_deg, step_m: float = 0.22, start=(X0, Y0), heading_deg: float = 90.0, backwards=False):
    """Poses (n, 3) of a cart turning by ``dh_deg[i]`` before step i and moving
    ``step_m`` along its heading (against it when ``backwards``)."""
    dh = np.broadcast_to(np.radians(np.asarray(dh_deg, float)), (n,))
    out = np.zeros((n, 3))
    x, y, h = start[0], start[1], math.radians(heading_deg)
    for i in range(n):
        if i:
            h += dh[i]
            s = -step_m if backwards else step_m
            x, y = x + s * math.cos(h), y + s * math.sin(h)
        out[i] = x, y, h
    return out


def labelled_change(v: Video) -> tuple[np.ndarray, np.ndarray]:
    """Labelled heading change and direction of the displacement (earlier body frame) per step."""
    dth = np.r_[np.nan, wrap_rad(np.diff(v.heading_rad))]
    dp = np.diff(v.pos_m, axis=0)
    h0 = v.heading_rad[:-1]
    fwd = np.cos(h0) * dp[:, 0] + np.sin(h0) * dp[:, 1]
    left = -np.sin(h0) * dp[:, 0] + np.cos(h0) * dp[:, 1]
    return dth, np.r_[np.nan, np.arctan2(left, fwd)]


def small_config(**odo) -> OdometryConfig:
    return OdometryConfig(odometry=OdometrySection(calibration_steps=80, **odo),
                          camera=CameraSection(calibration_pairs=60))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("odo")
    wig = np.r_[0.0, np.diff(6.0 * np.sin(np.arange(26) / 2.5))]  # the heading wiggles +-6 deg, both ways
    ref = [write_video(root / "ref", 1, drive(26, wig)),
           write_video(root / "ref", 2, drive(26, -wig, start=(X0 + 0.3, 2.8), heading_deg=-90.0))]
    turns = np.r_[0.0, np.full(6, 4.0), np.full(6, -5.0), np.zeros(5)]  # left, then right, then straight
    query = write_video(root / "q", 4, drive(len(turns), turns, step_m=0.2, start=(X0 + 0.3, -2.2)))
    return root, ref, query


@pytest.fixture(scope="module")
def calibrated(scene, tmp_path_factory):
    root, ref, query = scene
    cache = tmp_path_factory.mktemp("cache")
    vo = VisualOdometry(small_config(), cache)
    return vo, vo.steps(query, ref), cache


def test_heading_change_sign_and_magnitude_on_rendered_frames(scene, calibrated):
    _, ref, query = scene
    vo, st, _ = calibrated
    cam = vo.camera(ref)
    assert cam.calibrated, cam.info
    lab, lab_dir = labelled_change(query)
    has = st.kind != EMPTY
    assert has[1:].mean() >= 0.8, st.summary()
    err = np.degrees(np.abs(wrap_rad(st.dtheta_rad - lab)))[has]
    assert np.median(err) < 0.5 and err.max() < 1.5, (err, st.summary())
    turning = has & (np.abs(lab) > np.radians(3))
    assert turning.sum() >= 8
    assert np.all(np.sign(st.dtheta_rad[turning]) == np.sign(lab[turning]))  # left is positive, right negative
    # the direction of the displacement: straight ahead, within a few degrees of the labels
    full = st.kind == FULL
    assert full.sum() >= 8
    assert np.median(np.degrees(np.abs(wrap_rad(st.dir_rad[full] - lab_dir[full])))) < 6.0
    assert np.all(np.isfinite(st.sigma_theta_rad[has])) and np.all(st.sigma_theta_rad[has] > 0)
    assert np.all(np.isnan(st.dir_rad[~full])) and np.all(np.isnan(st.sigma_dir_rad[~full]))


def test_backwards_motion_points_backwards(scene, calibrated, tmp_path):
    _, ref, _ = scene
    vo, _, _ = calibrated
    back = write_video(tmp_path / "b", 5, drive(8, 0.0, step_m=0.25, start=(X0 + 0.1, 0.5), backwards=True))
    st = vo.steps(back, ref)
    full = st.kind == FULL
    assert full.sum() >= 4, st.summary()
    assert np.all(np.abs(np.degrees(st.dir_rad[full])) > 150), np.degrees(st.dir_rad)


def test_odometry_contract(scene, calibrated):
    _, ref, query = scene
    vo, st, _ = calibrated
    pairs = vo.timing["pairs"]
    odo = vo.estimate(query, ref)
    assert vo.timing["pairs"] == pairs  # the fixture's steps, memoised: no pair matched again
    assert isinstance(odo, Odometry) and len(odo) == len(query)
    odo.check(len(query))
    assert not odo.has_rotation[0] and not odo.has_direction[0] and st.reason[0] == R_FIRST
    assert not odo.has_displacement.any() and np.all(np.isnan(odo.sigma_xy_m))  # no scale from one camera
    assert np.array_equal(odo.has_rotation, st.kind != EMPTY)
    assert np.array_equal(odo.has_direction, st.kind == FULL)


def test_time_gap_gives_an_empty_step(scene, calibrated, tmp_path):
    _, ref, _ = scene
    vo, _, _ = calibrated
    poses = drive(8, 2.0, start=(X0 + 0.1, -1.0))
    frames = np.arange(8) * STEP_FRAMES + 500
    frames[5:] += int(2.0 * FRAME_RATE_HZ)  # 2 s more between frames 4 and 5 (the images still overlap)
    v = write_video(tmp_path / "g", 6, poses, frames)
    st = vo.steps(v, ref)
    assert st.kind[5] == EMPTY and st.reason[5] == R_GAP
    assert np.all(st.kind[[1, 2, 3, 4, 6, 7]] != EMPTY), st.summary()
    # the same frames with a larger allowed gap: the step is measured
    loose = VisualOdometry(small_config(max_dt_s=3.0), calibrated[2])
    assert loose.steps(v, ref).kind[5] != EMPTY


def test_standing_cart_rotation_zero_and_no_direction(scene, calibrated, tmp_path):
    _, ref, _ = scene
    vo, _, _ = calibrated
    poses = drive(6, 0.0, start=(X0 + 0.1, -1.5))
    poses[3:] = poses[2]  # stands from frame 2 on (only the image noise changes)
    v = write_video(tmp_path / "s", 7, poses)
    st = vo.steps(v, ref)
    for i in (3, 4, 5):
        assert st.kind[i] == ROTATION and st.reason[i] == R_STATIC, st.summary()
        assert abs(np.degrees(st.dtheta_rad[i])) < 0.2
        assert np.isnan(st.dir_rad[i])
    assert st.kind[1] == FULL and st.kind[2] == FULL


def test_textureless_frame_gives_empty_steps_without_error(scene, calibrated, tmp_path):
    _, ref, _ = scene
    vo, _, _ = calibrated
    v = write_video(tmp_path / "t", 8, drive(6, 1.0, start=(X0 + 0.1, -1.2)), grey=(3,))
    st = vo.steps(v, ref)
    assert st.kind[3] == EMPTY and st.kind[4] == EMPTY
    assert st.reason[3] == R_FEW_MATCHES and st.reason[4] == R_FEW_MATCHES
    assert st.kind[2] != EMPTY and st.kind[5] != EMPTY
    odo = st.odometry()
    assert not odo.has_rotation[3] and not odo.has_rotation[4]


def test_deterministic_and_calibration_cached(scene, calibrated):
    _, ref, query = scene
    vo, st, cache = calibrated
    files = sorted((cache / "odometry").glob("*.json"))
    assert files  # one per config calibrated so far (other tests may add theirs)
    for f in files:
        d = json.loads(f.read_text())
        assert d["info"]["videos"] == [1, 2] and min(d["theta"]["sigma"]) > 0
    again = VisualOdometry(small_config(), cache).steps(query, ref)  # camera and sigmas read back from the cache
    fresh = VisualOdometry(small_config(), None).steps(query, ref)   # computed again from nothing
    for other in (again, fresh):
        for f in ("kind", "reason", "inliers", "dtheta_rad", "dir_rad", "sigma_theta_rad", "sigma_dir_rad"):
            assert np.array_equal(getattr(st, f), getattr(other, f), equal_nan=True), f
    # another config keys another calibration
    assert sorted((cache / "odometry").glob("*.json")) == files  # the same config: read back, nothing new
    VisualOdometry(small_config(coverage=0.9), cache).calibration(ref)
    assert len(list((cache / "odometry").glob("*.json"))) == len(files) + 1


def test_sigma_fit_has_normal_coverage():
    rng = np.random.default_rng(0)
    c = rng.random(6000)                      # how sideways a step is
    true = 0.002 * (1.0 + 6.0 * c)            # errors grow with it
    err = np.abs(rng.normal(0, true))
    m = fit_sigma(err, c, bins=6, coverage=0.683, floor=1e-6, default=1.0)
    assert np.all(np.diff(m.sigma) >= 0) and m.sigma[-1] > 3 * m.sigma[0]
    z = err / m(c)
    assert abs((z <= 1).mean() - 0.683) < 0.02 and abs((z <= 1.96).mean() - 0.95) < 0.02
    for part in (c < 0.3, c > 0.7):           # the coverage holds along the covariate, not only pooled
        assert abs((z[part] <= 1).mean() - 0.683) < 0.04
    flat = fit_sigma(err, np.zeros_like(c), bins=6, coverage=0.683, floor=1e-6, default=1.0)
    assert len(flat.sigma) == 1
    few = fit_sigma(err[:5], c[:5], bins=6, coverage=0.683, floor=1e-6, default=0.3)
    assert few.sigma == (0.3,)


def test_odometry_config_file_mirrors_defaults_and_is_strict(tmp_path):
    assert load_config("odometry", default_config_path("odometry")) == OdometryConfig()
    bad = tmp_path / "o.toml"
    bad.write_text("[odometry]\nmax_dt = 1.0\n")
    with pytest.raises(ConfigError, match="max_dt"):
        load_config("odometry", bad)
    bad.write_text("[odometry]\ncoverage = 1.5\n")
    with pytest.raises(ConfigError, match="coverage"):
        load_config("odometry", bad)
    bad.write_text("[odometry]\nransac = \"lmeds\"\n")
    with pytest.raises(ConfigError, match="ransac"):
        load_config("odometry", bad)
    assert replace(OdometryConfig().odometry, max_dt_s=2.0).max_dt_s == 2.0


def test_one_frame_video_and_unlabelled_reference_fall_back(scene, tmp_path):
    _, _, query = scene
    vo = VisualOdometry(small_config(), None)
    one = replace(query, names=query.names[:1], frame=query.frame[:1], image_paths=query.image_paths[:1],
                  pos_m=None, heading_rad=None)
    odo = vo.estimate(one, [])
    assert len(odo) == 1 and not odo.has_rotation.any()
    # no labelled reference: the config's camera and default sigmas, still an estimate
    st = vo.steps(replace(query, pos_m=None, heading_rad=None), [])
    assert not vo.camera([]).calibrated
    has = st.kind != EMPTY
    assert has.sum() >= 10
    assert np.allclose(st.sigma_theta_rad[has], np.radians(vo.cfg.odometry.default_sigma_theta_deg))


def test_every_key_of_odometry_toml_is_there_and_commented():
    import dataclasses
    lines = default_config_path("odometry").read_text().splitlines()
    cfg = OdometryConfig()
    for sec in dataclasses.fields(cfg):
        for f in dataclasses.fields(getattr(cfg, sec.name)):
            assert [ln for ln in lines if ln.split("=")[0].strip() == f.name], f"[{sec.name}] {f.name} missing"
    for ln in lines:
        if "=" in ln and not ln.lstrip().startswith("#"):
            assert "#" in ln, f"odometry.toml: key without a comment: {ln!r}"


def test_steps_are_cached_on_disk_and_read_back_without_matching(scene, calibrated, monkeypatch):
    """Issue 17: a later process reads a video's steps from CACHE/odometry/steps (keyed by
    its images, times, config, camera and sigmas) instead of matching its frame pairs again."""
    _, ref, query = scene
    _, st, cache = calibrated
    assert list((cache / "odometry" / "steps").glob("*.npz"))
    vo = VisualOdometry(small_config(), cache)
    monkeypatch.setattr(VisualOdometry, "_compute_steps", lambda *a: pytest.fail("matched again"))
    back = vo.steps(query, ref)
    for f in ("kind", "reason", "matches", "inliers", "dt_s", "dtheta_rad", "dir_rad", "sigma_theta_rad",
              "sigma_dir_rad"):
        assert np.array_equal(getattr(st, f), getattr(back, f), equal_nan=True), f
        assert getattr(st, f).dtype == getattr(back, f).dtype, f
    # another config (other sigmas) is another entry: computed, not read
    with pytest.raises(pytest.fail.Exception, match="matched again"):
        VisualOdometry(small_config(coverage=0.9), cache).steps(query, ref)


def test_threaded_pairs_equal_one_thread(scene, calibrated, monkeypatch):
    """Frame pairs matched side by side (ODOMETRY_THREADS, contiguous chunks) give the arrays
    one thread gives, floor fits at several pitches included; the timing counts every pair."""
    import carttrack.geometry.odometry as odo_mod
    _, ref, query = scene
    vo, _, _ = calibrated
    cam = vo.camera(ref)
    fs = vo.store.video_features(query)
    n = len(query)
    pairs = np.column_stack([np.arange(n - 1), np.arange(1, n)])
    monkeypatch.setattr(odo_mod, "MIN_PAIRS_PER_THREAD", 1)
    need = vo.pair_section.min_matches
    matched = sum(len(fs.get(a)[0]) >= need and len(fs.get(b)[0]) >= need for a, b in pairs.tolist())
    out = {}
    for threads in (1, 2):
        monkeypatch.setattr(odo_mod, "ODOMETRY_THREADS", threads)
        fresh = VisualOdometry(small_config(), None, store=vo.store)
        out[threads] = fresh.raw_steps(fs, query.t_s, pairs, cam, vo.pitch_grid_rad())
        assert fresh.timing["pairs"] == matched > 0
    status = out[1][2]
    assert (status == odo_mod.OK).any() and np.isfinite(out[1][6]).any()
    for a, b in zip(out[1], out[2]):
        np.testing.assert_array_equal(a, b)
