"""Geometry between images: camera model, local features, verification (closed-form, synthetic)."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from carttrack.angles import wrap_rad
from carttrack.config import CameraSection, VerifyConfig, VerifySection, default_config_path, load_config
from carttrack.errors import ConfigError
from carttrack.geometry.calibrate import calibrate_camera
from carttrack.geometry.camera import PinholeCamera, floor_to_camera
from carttrack.geometry.local_features import LocalFeatureSet, LocalFeatureStore, SiftExtractor
from carttrack.geometry.verification import (FEW_MATCHES, OK, STATIC, PairTable, Verifier, apply_verification, median,
                                             ratio_matches, ratio_matches_blocks, root_sift, two_view, verify_pair)
from carttrack.measurement import Measurements
from carttrack.trackers.calibration import fit_measurement_model
from carttrack.config import MeasurementConfig

CAM_H_M = 1.0
TRUE_F = 150.0


def world_points(n=1500, seed=0):
    """Points on two shelf walls at y = +-2 m, heights 0.2 to 1.8 m, x in -10..10 m."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-10, 10, n)
    y = np.where(rng.random(n) < 0.5, -2.0, 2.0) + rng.normal(0, 0.1, n)
    z = rng.uniform(0.2, 1.8, n)
    return np.column_stack([x, y, z]), rng.integers(0, 256, (n, 128)).astype(np.uint8)


def project(pts, desc, pos, heading, cam: PinholeCamera, mirror=False):
    """Pixel points and descriptors of the world points visible from a floor pose."""
    R = floor_to_camera(heading)
    c = np.array([pos[0], pos[1], CAM_H_M])
    Xc = (pts - c) @ R.T
    z = Xc[:, 2]
    ok = z > 0.3
    uv = np.full((len(pts), 2), -1.0)
    uv[ok] = Xc[ok, :2] / z[ok, None] * cam.focal_px + np.array(cam.principal_px)
    w, h = cam.size_wh
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return uv[ok].astype(np.float32), desc[ok]


def test_camera_matrix_and_scaling():
    cam = PinholeCamera(focal_px=140.0)
    K = cam.matrix
    assert K[0, 0] == 140 and K[0, 2] == 128 and K[1, 2] == 72
    assert np.allclose(cam.inverse_matrix @ K, np.eye(3))
    big = cam.scaled((512, 288))
    assert big.focal_px == 280 and big.principal_px == (256.0, 144.0)
    with pytest.raises(ValueError):
        PinholeCamera(focal_px=-1.0)


@pytest.mark.parametrize("turn_deg,step", [(8.0, (0.6, 0.25)), (-12.0, (0.4, -0.5)), (3.0, (-0.5, 0.3))])
def test_two_view_recovers_yaw_and_bearing_in_floor_terms(turn_deg, step):
    cam = PinholeCamera(focal_px=TRUE_F)  # right-handed floor: both signs -1
    pts, desc = world_points()
    h_r = 0.3
    p_r = np.array([0.0, 0.0])
    p_q = p_r + np.asarray(step)
    h_q = h_r + np.radians(turn_deg)
    ur, dr = project(pts, desc, p_r, h_r, cam)
    uq, dq = project(pts, desc, p_q, h_q, cam)
    g = verify_pair(uq, dq, ur, dr, cam, VerifySection())
    assert g.status == OK and g.inliers >= 50
    assert abs(np.degrees(cam.heading_change_rad(g.raw_yaw_rad)) - turn_deg) < 0.2
    true_bearing = np.arctan2(step[1], step[0])
    got = cam.floor_bearing_rad(h_r, g.raw_bearing_rad)
    assert abs(np.degrees(wrap_rad(got - true_bearing))) < 1.0
    # the other sign convention is measurably wrong
    other = cam.with_(lateral_sign=1)
    assert abs(np.degrees(wrap_rad(other.floor_bearing_rad(h_r, g.raw_bearing_rad) - true_bearing))) > 5.0


class FakeStore:
    """Local features of synthetic videos: exact projections, one descriptor per world point."""

    def __init__(self, sets):
        self.sets = sets
        self.extractor = type("E", (), {"params": {"fake": 1}})()

    def video_features(self, video):
        return self.sets[video.video_id]

    def videos_features(self, videos):
        return LocalFeatureSet.concatenate([self.sets[v.video_id] for v in videos])


@dataclasses.dataclass
class FakeVideo:
    video_id: int
    names: list
    t_s: np.ndarray
    pos_m: np.ndarray
    heading_rad: np.ndarray

    @property
    def labelled(self):
        return True

    def __len__(self):
        return len(self.names)


def synthetic_video(vid, cam, pts, desc, n=60, mirror=False, seed=0):
    """A cart driving along the aisle with gentle turns (true poses in a right-handed
    floor frame); labels mirrored (y -> -y, heading -> -heading) when ``mirror``."""
    rng = np.random.default_rng(seed + vid)
    h = 0.15 * np.sin(np.arange(n) / 6.0) + rng.normal(0, 0.01, n) + (np.pi if vid % 2 else 0.0)
    pos = np.zeros((n, 2))
    pos[0] = (-5.0 if vid % 2 == 0 else 5.0, rng.uniform(-0.5, 0.5))
    for i in range(1, n):
        pos[i] = pos[i - 1] + 0.2 * np.array([np.cos(h[i - 1]), np.sin(h[i - 1])])
    feats = [project(pts, desc, pos[i], h[i], cam) for i in range(n)]
    offs = np.concatenate([[0], np.cumsum([len(f[0]) for f in feats])])
    names = [f"{vid}L{i:06d}.jpg" for i in range(n)]
    fs = LocalFeatureSet(tuple(names), offs, np.concatenate([f[0] for f in feats]),
                         np.concatenate([f[1] for f in feats]))
    lp = pos * np.array([1.0, -1.0]) if mirror else pos
    lh = -h if mirror else h
    return FakeVideo(vid, names, np.arange(n) / 3.0, lp, wrap_rad(lh)), fs


@pytest.mark.parametrize("mirror", [False, True])
def test_calibration_recovers_focal_and_sign_conventions(mirror):
    cam = PinholeCamera(focal_px=TRUE_F)
    pts, desc = world_points()
    vids, sets = [], {}
    for vid in (0, 1):
        v, fs = synthetic_video(vid, cam, pts, desc, mirror=mirror)
        vids.append(v)
        sets[vid] = fs
    got = calibrate_camera(vids, FakeStore(sets), CameraSection(calibration_pairs=40, focal_px=120.0), VerifySection())
    assert got.calibrated
    assert abs(got.focal_px - TRUE_F) <= 5.0, got.info
    want = 1 if mirror else -1
    assert got.yaw_sign == want and got.lateral_sign == want, got.info
    assert got.info["yaw_median_abs_err_deg"] < got.info["yaw_median_abs_err_deg_other_sign"]


def test_calibration_off_returns_config_camera():
    got = calibrate_camera([], FakeStore({}), CameraSection(calibrate=False, focal_px=111.0, yaw_sign=1),
                           VerifySection())
    assert got.focal_px == 111.0 and got.yaw_sign == 1 and not got.calibrated


def _retrieval_measurements(query, ref, ref_pos, ref_head, k=4):
    """Candidates: the k nearest reference frames (a perfect retrieval), scores falling with rank."""
    d = np.linalg.norm(query.pos_m[:, None] - ref_pos[None], axis=2)
    idx = np.argsort(d, axis=1)[:, :k]
    n = len(query)
    return Measurements(tuple(query.names), query.t_s.copy(), ref_pos[idx], ref_head[idx],
                        np.tile(np.linspace(0.9, 0.8, k), (n, 1)), np.ones((n, k), bool), None, idx, "retrieval:test")


def test_verification_refines_pose_from_bearings():
    cam = PinholeCamera(focal_px=TRUE_F)
    pts, desc = world_points()
    ref, rfs = synthetic_video(0, cam, pts, desc, n=50)
    q, qfs = synthetic_video(2, cam, pts, desc, n=20, seed=5)
    meas = _retrieval_measurements(q, ref, ref.pos_m, ref.heading_rad)
    vm = Verifier(VerifySection(), cam).verify(meas, qfs, rfs)
    ev = vm.evidence
    assert ev.refined.mean() > 0.8 and ev.verified[:, 0].all()
    pe0 = np.linalg.norm(meas.pos_m[:, 0] - q.pos_m, axis=1)
    pe1 = np.linalg.norm(vm.pos_m[:, 0] - q.pos_m, axis=1)
    oe1 = np.abs(np.degrees(wrap_rad(vm.heading_rad[:, 0] - q.heading_rad)))
    assert np.median(pe1[ev.refined]) < 0.05 < np.median(pe0[ev.refined])
    assert np.median(oe1) < 0.3
    assert np.all(np.isfinite(vm.pos_m)) and np.all(np.isfinite(ev.refined_cov))


def test_degenerate_pairs_fall_back_without_error():
    cfg = VerifySection()
    cam = PinholeCamera()
    ex = SiftExtractor()
    blank = np.zeros((144, 256), np.uint8)
    kb, db = ex.detect(blank)
    assert len(kb) == 0 and db.dtype == np.uint8
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((144, 256)) * 255).astype(np.uint8), (3, 3), 0)
    kt, dt = ex.detect(tex)
    assert len(kt) > 50
    g = verify_pair(kb, db, kt, dt, cam, cfg)  # blank vs texture
    assert g.status == FEW_MATCHES and not g.yaw_ok and g.inliers == 0
    g = verify_pair(kt, dt, kt, dt, cam, cfg)  # the same image: a static view, yaw 0, no bearing
    assert g.status == STATIC and g.yaw_ok and not g.bearing_ok and g.raw_yaw_rad == 0.0
    g = verify_pair(kt[:8], dt[:8], kt, dt, cam, cfg)  # too few keypoints
    assert g.status == FEW_MATCHES
    g = two_view(rng.random((30, 2)) * 200, rng.random((30, 2)) * 200, cam, cfg)  # random matches
    assert not (g.yaw_ok and g.inliers >= cfg.min_inliers)
    assert all(np.isfinite([g.raw_yaw_rad, g.raw_bearing_rad]))


def test_nothing_verified_keeps_appearance_candidates():
    n, k = 5, 3
    rng = np.random.default_rng(1)
    meas = Measurements(tuple(f"{i}.jpg" for i in range(n)), np.arange(n, dtype=float), rng.normal(size=(n, k, 2)),
                        rng.uniform(-3, 3, (n, k)), np.tile([0.9, 0.8, 0.7], (n, 1)), np.ones((n, k), bool), None,
                        np.tile(np.arange(k), (n, 1)), "retrieval:x")
    vm = apply_verification(meas, PairTable.empty(n, k), PinholeCamera(), VerifySection())
    assert vm.k == k + 1 and not vm.valid[:, k].any()
    assert np.allclose(vm.pos_m[:, :k], meas.pos_m) and np.allclose(vm.heading_rad[:, :k], meas.heading_rad)
    assert not vm.evidence.refined.any() and not vm.evidence.verified.any()
    assert np.array_equal(vm.best().pos_m, meas.best().pos_m)


def _write_images(folder, n, seed):
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        img = cv2.GaussianBlur((rng.random((144, 256)) * 255).astype(np.uint8), (3, 3), 0)
        p = folder / f"{i:06d}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return paths


def test_local_feature_cache_round_trip_and_content_key(tmp_path):
    paths = _write_images(tmp_path, 3, 0)
    names = [p.name for p in paths]
    store = LocalFeatureStore(SiftExtractor(), tmp_path / "cache")
    a = store.features(paths, names)
    files = list((tmp_path / "cache" / "local_features").rglob("*.npz"))
    assert len(files) == 1
    calls = []
    fresh = LocalFeatureStore(SiftExtractor(), tmp_path / "cache")
    fresh.extractor.extract = lambda *a, **k: calls.append(1)  # must not be called: read from the cache
    b = fresh.features(paths, names)
    assert not calls and b.names == a.names
    assert np.array_equal(a.offsets, b.offsets) and np.array_equal(a.descriptors, b.descriptors)
    assert b.descriptors.dtype == np.uint8 and np.diff(b.offsets).max() <= SiftExtractor().cfg.max_keypoints
    _write_images(tmp_path, 1, 7)  # image 0 changes: a new key, recomputed
    c = LocalFeatureStore(SiftExtractor(), tmp_path / "cache").features(paths, names)
    assert len(list((tmp_path / "cache" / "local_features").rglob("*.npz"))) == 2
    assert not np.array_equal(c.descriptors[:c.offsets[1]], a.descriptors[:a.offsets[1]])


def test_inlier_evidence_is_calibrated_into_the_weights():
    """Calibration pairs where the verified candidate (not rank 0) is right: the fitted
    inlier gain is positive and the model weights the verified candidate up."""
    rng = np.random.default_rng(3)
    n, k = 400, 4
    gt = rng.uniform(-10, 10, (n, 2))
    gh = rng.uniform(-3, 3, n)
    right = rng.integers(0, k, n)
    pos = gt[:, None] + rng.normal(0, 3.0, (n, k, 2))
    pos[np.arange(n), right] = gt + rng.normal(0, 0.2, (n, 2))
    head = np.tile(gh[:, None], (1, k))
    inl = rng.integers(0, 15, (n, k))
    inl[np.arange(n), right] = rng.integers(40, 120, n)
    from carttrack.measurement import GeometricEvidence
    ev = GeometricEvidence(inl, inl >= 20, np.zeros(n, bool), np.tile(np.eye(3), (n, 1, 1)))
    meas = Measurements(tuple(f"{i}.jpg" for i in range(n)), np.arange(n) / 3.0, pos, head,
                        np.tile([0.9, 0.89, 0.88, 0.87], (n, 1)), np.ones((n, k), bool), None,
                        np.tile(np.arange(k), (n, 1)), "retrieval:x", ev)
    video = type("V", (), {"pos_m": gt, "heading_rad": gh, "names": meas.names, "video_id": 0})()
    model = fit_measurement_model([(meas, video)], MeasurementConfig(), 400.0)
    assert model.calibrated and model.inlier_gain > 0.5
    lw, _ = model.log_weights(meas)
    assert np.mean(np.argmax(lw, axis=1) == right) > 0.9


def test_verify_config_file_mirrors_defaults_and_is_strict(tmp_path):
    path = default_config_path("verify")
    assert load_config("verify", path) == VerifyConfig()
    text = path.read_text().splitlines()
    for sec in dataclasses.fields(VerifyConfig):
        for f in dataclasses.fields(getattr(VerifyConfig(), sec.name)):
            assert any(ln.split("=")[0].strip() == f.name for ln in text), f"{f.name} missing from verify.toml"
    bad = tmp_path / "v.toml"
    bad.write_text("[verify]\nratio = 1.5\n")
    with pytest.raises(ConfigError, match="verify.ratio"):
        load_config("verify", bad)
    bad.write_text("[camera]\nyaw_sign = 0\n")
    with pytest.raises(ConfigError, match="camera.yaw_sign"):
        load_config("verify", bad)
    bad.write_text("[verify]\nransac = \"magic\"\n")
    with pytest.raises(ConfigError, match="ransac"):
        load_config("verify", bad)


def test_cli_verification_on_by_default_and_off_with_flag(tmp_path, tiny_dataset, capsys):
    from carttrack.cli import main
    common = ["--data", str(tiny_dataset), "--tracker", "none", "--cache", str(tmp_path / "c"), "--no-progress"]
    assert main(["run", "1", "--out", str(tmp_path / "a.csv"), *common]) == 0
    on = capsys.readouterr().out
    assert "verification on (" in on
    assert (tmp_path / "c" / "local_features").is_dir()
    assert main(["run", "1", "--out", str(tmp_path / "b.csv"), "--no-verify", *common]) == 0
    assert "verification off" in capsys.readouterr().out
    assert main(["run", "1", "--out", str(tmp_path / "c.csv"), "--localizer", "cnn", "--verify-config",
                 str(tmp_path / "missing.toml"), *common]) == 2
    assert "missing.toml" in capsys.readouterr().err


def test_evaluate_compares_verified_and_not_in_one_run(tmp_path, tiny_dataset):
    from carttrack.data import load_dataset
    from carttrack.protocol import evaluate_lovo
    ev = evaluate_lovo(load_dataset(tiny_dataset), ["cnn"], ["none", "pf"], k=3, cache_dir=tmp_path / "c",
                       videos=[1], verify="both")
    assert set(ev.methods) == {"cnn", "cnn+pf", "cnn+verify", "cnn+verify+pf"}
    for m in ev.methods:
        r = ev.get(m, 1)
        assert np.all(np.isfinite(r.pe)) and np.all(np.isfinite(r.oe))


def test_concatenated_sets_index_like_one_set():
    rng = np.random.default_rng(0)
    sets = []
    for n in (3, 0, 2):
        counts = rng.integers(0, 5, n)
        offs = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        sets.append(LocalFeatureSet(tuple(f"{len(sets)}_{i}" for i in range(n)), offs,
                                    rng.random((offs[-1], 2)).astype(np.float32),
                                    rng.integers(0, 255, (offs[-1], 128)).astype(np.uint8)))
    cat = LocalFeatureSet.concatenate(sets)
    assert len(cat) == 5 and cat.names == ("0_0", "0_1", "0_2", "2_0", "2_1")
    assert np.array_equal(cat.get(3)[1], sets[2].get(0)[1]) and np.array_equal(cat.get(2)[0], sets[0].get(2)[0])
    with pytest.raises(IndexError):
        cat.get(5)


def test_cli_evaluate_compare_verify(tmp_path, tiny_dataset, capsys):
    from carttrack.cli import main
    common = ["evaluate", "--data", str(tiny_dataset), "--trackers", "none", "--videos", "1", "--k", "3",
              "--cache", str(tmp_path / "c"), "--no-progress", "--no-plots", "--out-dir", str(tmp_path / "e")]
    assert main([*common, "--compare-verify"]) == 0
    out = capsys.readouterr().out
    assert "| cnn+verify |" in out and "| cnn |" in out
    assert main([*common, "--compare-verify", "--no-verify"]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_matching_runs_on_one_blas_thread_with_identical_results(monkeypatch):
    """Verification and camera calibration limit BLAS to one thread while matching (the
    products lose up to 30x to threads on busy cores); results equal to unlimited BLAS."""
    import contextlib

    from threadpoolctl import threadpool_info, threadpool_limits

    import carttrack.geometry.calibrate as calibrate_mod
    import carttrack.geometry.verification as ver_mod
    cam = PinholeCamera(focal_px=TRUE_F)
    pts, desc = world_points()
    ref, rfs = synthetic_video(0, cam, pts, desc, n=30)
    q, qfs = synthetic_video(2, cam, pts, desc, n=12, seed=5)
    meas = _retrieval_measurements(q, ref, ref.pos_m, ref.heading_rad)
    vids, sets = [], {}
    for vid in (0, 1):
        v, fs = synthetic_video(vid, cam, pts, desc)
        vids.append(v)
        sets[vid] = fs
    cam_cfg = CameraSection(calibration_pairs=30, focal_px=120.0)
    seen, seen_blocks = [], []
    real_ratio, real_blocks = ver_mod.ratio_matches, ver_mod.ratio_matches_blocks

    def blas_threads():
        return max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

    def spy(sim, ratio):
        seen.append(blas_threads())
        return real_ratio(sim, ratio)

    def spy_blocks(sim, widths, ratio):
        seen_blocks.append(blas_threads())
        return real_blocks(sim, widths, ratio)

    monkeypatch.setattr(ver_mod, "ratio_matches", spy)
    monkeypatch.setattr(ver_mod, "ratio_matches_blocks", spy_blocks)
    monkeypatch.setattr(calibrate_mod, "ratio_matches", spy)
    with threadpool_limits(limits=2, user_api="blas"):
        limited = Verifier(VerifySection(), cam).pair_table(meas, qfs, rfs)
        cam_limited = calibrate_camera(vids, FakeStore(sets), cam_cfg, VerifySection())
        assert seen and set(seen) == {1}
        assert seen_blocks and set(seen_blocks) == {1}
        monkeypatch.setattr(ver_mod, "one_blas_thread", contextlib.nullcontext)
        monkeypatch.setattr(calibrate_mod, "one_blas_thread", contextlib.nullcontext)
        free = Verifier(VerifySection(), cam).pair_table(meas, qfs, rfs)
        cam_free = calibrate_camera(vids, FakeStore(sets), cam_cfg, VerifySection())
    for f in PairTable.FIELDS:
        assert np.array_equal(getattr(limited, f), getattr(free, f)), f
    assert (cam_limited.focal_px, cam_limited.yaw_sign, cam_limited.lateral_sign) == \
        (cam_free.focal_px, cam_free.yaw_sign, cam_free.lateral_sign)


def test_threaded_verification_equals_one_thread(monkeypatch):
    import carttrack.geometry.verification as ver_mod
    """Frames verified side by side (VERIFY_THREADS) give the table one thread gives."""
    cam = PinholeCamera(focal_px=TRUE_F)
    pts, desc = world_points()
    ref, rfs = synthetic_video(0, cam, pts, desc, n=50)
    q, qfs = synthetic_video(2, cam, pts, desc, n=20, seed=5)
    meas = _retrieval_measurements(q, ref, ref.pos_m, ref.heading_rad)
    tabs = {}
    for n in (1, 2):
        monkeypatch.setattr(ver_mod, "VERIFY_THREADS", n)
        v = Verifier(VerifySection(), cam)
        tabs[n] = v.pair_table(meas, qfs, rfs)
        assert v.timing["frames"] == len(meas) and v.timing["pairs"] > 0
        assert len(v._memo) == int(v.timing["pairs"])
    assert (tabs[1].status == ver_mod.OK).any()
    for f in PairTable.FIELDS:
        assert np.array_equal(getattr(tabs[1], f), getattr(tabs[2], f)), f


@pytest.mark.parametrize("widths", [[40, 40, 40], [40, 25, 40, 1, 0, 40, 25], [2], []])
def test_ratio_matches_blocks_equal_one_block_at_a_time(widths):
    """The block ratio test gives, per block, exactly the matches of the one-block test
    (``ratio_matches``, the code every pair used before): equal widths side by side,
    equal widths apart, widths 0 and 1, ties."""
    rng = np.random.default_rng(3)
    raw_q = rng.integers(0, 255, (30, 128))
    dq = root_sift(raw_q.astype(np.uint8))
    drs = []
    for w in widths:  # each reference image: noisy copies of some query descriptors, the rest random
        raw = rng.integers(0, 255, (w, 128))
        m = min(w, 15)
        raw[:m] = np.clip(raw_q[rng.permutation(30)[:m]] + rng.integers(-8, 9, (m, 128)), 0, 255)
        drs.append(root_sift(raw.astype(np.uint8)))
    if widths and widths[0] >= 3:
        drs[0][1] = drs[0][0]  # a duplicated descriptor: a tie in the maximum (the first one wins)
    big = dq @ np.concatenate(drs).T if widths and sum(widths) else np.zeros((30, 0), np.float32)
    off = np.cumsum([0] + widths)
    want = [ratio_matches(big[:, off[n]:off[n + 1]].copy(), 0.8) for n in range(len(widths))]
    got = ratio_matches_blocks(big.copy(), widths, 0.8)
    assert len(got) == len(want)
    for (gq, gr), (wq, wr) in zip(got, want):
        assert np.array_equal(gq, wq) and np.array_equal(gr, wr)
    assert any(len(g[0]) for g in got) or not sum(widths) or max(widths) < 2


def test_median_is_numpys_bit_for_bit():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 10, 11, 300):
        a = rng.normal(size=n) * 1e3
        assert median(a) == float(np.median(a))
        t = np.round(a)  # ties
        assert median(t) == float(np.median(t))
    assert np.isnan(median(np.array([1.0, np.nan, 2.0])))


def test_verifier_root_sift_memo_is_bounded_and_exact(monkeypatch):
    import carttrack.geometry.verification as ver_mod
    monkeypatch.setattr(ver_mod, "ROOT_SIFT_MEMO", 3)
    v = Verifier(VerifySection(), PinholeCamera(focal_px=TRUE_F))
    rng = np.random.default_rng(1)
    descs = {f"r{i}": rng.integers(0, 255, (20, 128)).astype(np.uint8) for i in range(5)}
    for name, d in descs.items():
        assert np.array_equal(v._root_sift_ref(name, d), root_sift(d))
    assert list(v._root) == ["r2", "r3", "r4"]
    first = v._root_sift_ref("r3", descs["r3"])
    assert first is v._root_sift_ref("r3", descs["r3"]) and list(v._root) == ["r2", "r4", "r3"]


def test_applied_verification_is_cached_and_read_back_exactly(tmp_path, monkeypatch, caplog):
    """``Verifier.verify`` keeps its applied result (re-ranking, refined poses) on disk: a
    second verifier reads it back array for array without applying again; other settings
    are another entry; a damaged entry is recomputed with a warning."""
    import carttrack.geometry.verification as ver_mod
    cam = PinholeCamera(focal_px=TRUE_F)
    pts, desc = world_points()
    ref, rfs = synthetic_video(0, cam, pts, desc, n=50)
    q, qfs = synthetic_video(2, cam, pts, desc, n=20, seed=5)
    meas = _retrieval_measurements(q, ref, ref.pos_m, ref.heading_rad)
    first = Verifier(VerifySection(), cam, tmp_path).verify(meas, qfs, rfs)
    entries = sorted((tmp_path / "verification" / "applied").glob("*.npz"))
    assert len(entries) == 1 and first.evidence.refined.any()
    calls = []
    real = ver_mod.apply_verification
    monkeypatch.setattr(ver_mod, "apply_verification", lambda *a: calls.append(1) or real(*a))
    again = Verifier(VerifySection(), cam, tmp_path).verify(meas, qfs, rfs)
    assert calls == []
    for f in ("pos_m", "heading_rad", "score", "valid", "ref_index"):
        a, b = getattr(first, f), getattr(again, f)
        assert a.dtype == b.dtype and np.array_equal(a, b), f
    for f in ("inliers", "verified", "refined", "refined_cov"):
        assert np.array_equal(getattr(first.evidence, f), getattr(again.evidence, f)), f
    assert again.names == meas.names and again.source == first.source and again.cov is None
    other = Verifier(VerifySection(cluster_radius_m=0.5), cam, tmp_path).verify(meas, qfs, rfs)
    assert calls == [1] and len(list((tmp_path / "verification" / "applied").glob("*.npz"))) == 2
    assert not np.array_equal(other.evidence.refined, first.evidence.refined) or \
        not np.array_equal(other.pos_m, first.pos_m)
    raw = entries[0].read_bytes()
    entries[0].write_bytes(raw[:len(raw) // 2])
    with caplog.at_level("WARNING", logger="carttrack.geometry.verification"):
        mended = Verifier(VerifySection(), cam, tmp_path).verify(meas, qfs, rfs)
    assert calls == [1, 1] and "unreadable applied-verification cache" in caplog.text
    assert np.array_equal(mended.pos_m, first.pos_m)
    assert entries[0].read_bytes() == raw  # written again, whole


def test_code_digest_names_the_files_and_their_bytes():
    """``cache.code_digest``: the key part that makes changed code never read older results
    (verification's applied cache, the odometry, the trackers' fits, the covariance fits)."""
    from pathlib import Path

    import carttrack.geometry.camera as camera_mod
    import carttrack.geometry.verification as ver_mod
    from carttrack.cache import code_digest
    a, b = Path(ver_mod.__file__), Path(camera_mod.__file__)
    d = code_digest(a, b)
    assert len(d) == 16 and d == code_digest(a, b) and d != code_digest(b, a) and d != code_digest(a)
    import hashlib
    root = Path(ver_mod.__file__).resolve().parents[1]
    h = hashlib.sha1()
    for f in (a, b):
        h.update(str(f.resolve().relative_to(root)).encode())
        h.update(f.read_bytes())
    assert d == h.hexdigest()[:16]
