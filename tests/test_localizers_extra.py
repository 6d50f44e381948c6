"""Fisher / triplet / PoseNet / SVR localizers on small synthetic data (no /work/shared)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import FakeExtractor as _SharedFake

from carttrack.data import Video
from carttrack.errors import ConfigError
from carttrack.features import FeatureStore
from carttrack.measurement import Measurements

W, H = 256, 144


# --- synthetic store: a loop, images whose texture depends on the pose ------------

def _image(x: float, y: float, heading: float, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    a = 0.05 + 0.02 * np.cos(heading)
    img = (127 + 60 * np.sin(a * xx + 0.3 * x) * np.cos(0.07 * yy + 0.2 * y + heading)
           + 30 * np.sin(0.11 * (xx + yy) + x - y))
    img = img[..., None] + np.array([0, 15, -15], np.float32) * np.sin(heading + x)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _video(root: Path, vid: int, n: int, rng: np.random.Generator, offset: float) -> Video:
    s = np.linspace(0, 2 * np.pi, n, endpoint=False) + offset
    pos = np.column_stack([6 * np.cos(s), 3 * np.sin(s)]) + rng.normal(0, 0.05, (n, 2))
    head = np.arctan2(3 * np.cos(s), -6 * np.sin(s))
    frame = 20 * np.arange(1, n + 1)
    names, paths = [], []
    for i in range(n):
        name = f"{vid}L{frame[i]:06d}.jpg"
        p = root / "images" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), _image(pos[i, 0], pos[i, 1], head[i], rng)[:, :, ::-1].copy())
        names.append(name)
        paths.append(p)
    return Video(vid, names, frame, paths, pos, head)


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    root = tmp_path_factory.mktemp("egocart")
    rng = np.random.default_rng(0)
    return [_video(root, v, 24, rng, 0.05 * j) for j, v in enumerate((1, 2, 4, 6))]


def FakeExtractor():
    """The shared fake (tests/conftest.py) with an 8x16 thumbnail."""
    return _SharedFake(thumb_wh=(16, 8), center="mid")


def _store(tmp_path) -> FeatureStore:
    return FeatureStore(FakeExtractor(), tmp_path / "cache")


def _check_retrieval(m: Measurements, video: Video, k: int):
    assert isinstance(m, Measurements)
    assert m.pos_m.shape == (len(video), k, 2) and m.cov is None
    assert list(m.names) == list(video.names)
    assert np.all(np.diff(m.score, axis=1) <= 1e-6)


def _check_accuracy(m: Measurements, video: Video, refs: list[Video], share: float = 0.5):
    """The rank-0 estimates beat guessing the reference set's mean position: their mean
    position error is at most ``share`` of that guess's."""
    from carttrack.metrics import frame_errors
    pe, _ = frame_errors(m.best(), video)
    guess = np.hypot(*(video.pos_m - np.concatenate([r.pos_m for r in refs]).mean(0)).T).mean()
    assert pe.mean() <= share * guess, (m.source, pe.mean(), guess)


def _check_regression(m: Measurements, video: Video):
    assert m.k == 1 and m.cov.shape == (len(video), 1, 3, 3)
    assert np.all(np.linalg.eigvalsh(m.cov[0, 0]) > 0)
    assert np.allclose(m.cov, m.cov[:1])
    assert np.all(np.isfinite(m.pos_m)) and np.all(np.abs(m.heading_rad) <= np.pi)


# --- Fisher vectors -------------------------------------------------------------

def test_fisher_vector_closed_form_properties():
    from carttrack.localizers.fisher import fisher_vectors
    rng = np.random.default_rng(1)
    K, D, T = 5, 6, 40
    X = rng.normal(size=(3, T, D)).astype(np.float32)
    w = rng.dirichlet(np.ones(K))
    mu = rng.normal(size=(K, D)).astype(np.float32)
    var = rng.uniform(0.5, 2.0, size=(K, D)).astype(np.float32)
    fv = fisher_vectors(X, w, mu, var)
    assert fv.shape == (3, 2 * K * D)
    assert np.allclose(np.linalg.norm(fv, axis=1), 1.0, atol=1e-5)
    raw = fisher_vectors(X, w, mu, var, power=None, l2=False)
    powered = fisher_vectors(X, w, mu, var, power=0.5, l2=False)
    nz = np.abs(raw) > 1e-6
    assert np.array_equal(np.sign(raw[nz]), np.sign(powered[nz]))
    assert np.allclose(np.abs(powered), np.sqrt(np.abs(raw)), atol=1e-5)


def test_fisher_vector_one_component_is_the_analytic_gradient():
    from carttrack.localizers.fisher import fisher_vectors
    rng = np.random.default_rng(2)
    D, T = 4, 50
    X = rng.normal(1.0, 2.0, size=(T, D)).astype(np.float32)
    mu = np.array([[0.5, -1.0, 2.0, 0.0]], np.float32)
    var = np.array([[1.0, 4.0, 0.25, 2.0]], np.float32)
    fv = fisher_vectors(X, np.array([1.0]), mu, var, power=None, l2=False)[0]
    z = (X - mu) / np.sqrt(var)
    assert np.allclose(fv[:D], z.mean(0), atol=1e-5)
    assert np.allclose(fv[D:], (z ** 2 - 1).mean(0) / np.sqrt(2), atol=1e-4)


def test_dense_sift_grid_and_fisher_localizer(videos, tmp_path, monkeypatch):
    from carttrack.localizers import fisher as fmod
    cfg = dict(pca_dim=8, n_components=4, fit_frames=30, fit_desc_per_frame=20, gmm_max_iter=5, step=16)
    loc = fmod.FisherLocalizer(tmp_path / "cache", k=3, **cfg)
    raw = loc.sift.extract(videos[0].image_paths[:2])
    assert raw.dtype == np.uint8 and raw.shape == (2, loc.sift.n_desc * 128)
    assert np.all(np.abs(loc.sift.positions()) <= 0.5)
    loc.fit(videos[:3])
    assert loc.index.features.dtype == np.float16 and loc.index.features.shape[1] == 2 * 4 * 10 == loc.dim
    _check_retrieval(loc.localize(videos[3]), videos[3], 3)
    _check_retrieval(loc.localize_tc(videos[3]), videos[3], 3)
    _check_accuracy(loc.localize(videos[3]), videos[3], videos[:3])
    # second fit: PCA + GMM come from the cache
    monkeypatch.setattr(fmod.FisherLocalizer, "_fit_pca_gmm", lambda self, ref: pytest.fail("retrained"))
    again = fmod.FisherLocalizer(tmp_path / "cache", k=3, **cfg).fit(videos[:3])
    assert not again.trained
    assert np.array_equal(again.index.features, loc.index.features)


# --- triplet ----------------------------------------------------------------------

def test_triplet_pair_rules():
    from carttrack.localizers.triplet import negative_mask, positive_mask
    a = np.zeros((1, 2))
    pb = np.array([[0.29, 0], [0.31, 0], [0, 0.2], [0.1, 0.1], [0.0, 0.0]])
    hb = np.radians([44, 0, 46, 179.0 + 2.0, 0])
    m = positive_mask(a, np.array([0.0]), pb, hb)[0]
    assert m.tolist() == [True, False, False, False, True]
    # headings wrap: 179 deg and -179 deg are 2 deg apart
    assert positive_mask(a, np.radians([179.0]), a, np.radians([-179.0]))[0, 0]
    assert np.array_equal(negative_mask(a, np.array([0.0]), pb, hb), ~positive_mask(a, np.array([0.0]), pb, hb))


def test_triplet_deterministic_and_cached(videos, tmp_path, monkeypatch):
    from carttrack.localizers import triplet as tmod
    cfg = dict(hidden=16, dim=8, epochs=2, batch=16, mine_top=5, n_hard=3, n_rand=2)
    st = FeatureStore(FakeExtractor(), None)  # no cache: both train
    a = tmod.TripletLocalizer(st, k=4, seed=3, **cfg).fit(videos[:3])
    b = tmod.TripletLocalizer(st, k=4, seed=3, **cfg).fit(videos[:3])
    c = tmod.TripletLocalizer(st, k=4, seed=4, **cfg).fit(videos[:3])
    ea, eb, ec = (x.embed(videos[3]) for x in (a, b, c))
    assert np.array_equal(ea, eb) and not np.allclose(ea, ec)
    assert np.allclose(np.linalg.norm(ea, axis=1), 1.0, atol=1e-5) and ea.shape == (len(videos[3]), 8)
    _check_retrieval(a.localize(videos[3]), videos[3], 4)
    _check_retrieval(a.localize_tc(videos[3]), videos[3], 4)
    _check_accuracy(a.localize(videos[3]), videos[3], videos[:3])
    cached = tmod.TripletLocalizer(_store(tmp_path), k=4, seed=3, **cfg).fit(videos[:3])
    assert cached.trained
    monkeypatch.setattr(tmod, "train_triplet", lambda *a, **k: pytest.fail("retrained"))
    again = tmod.TripletLocalizer(_store(tmp_path), k=4, seed=3, **cfg).fit(videos[:3])
    assert not again.trained and np.array_equal(again.embed(videos[3]), cached.embed(videos[3]))
    assert cached.train_cpu_s == again.train_cpu_s > 0


# --- PoseNet / SVR ---------------------------------------------------------------

PN = dict(finetune_from=None, hidden=16, epochs=3, batch=16, betas=(500.0, 62.5))  # the frozen head
PN_TRAINED = dict(PN, hidden=64, epochs=40)  # enough training to beat a constant guess


def test_posenet_regression_outputs(videos, tmp_path, monkeypatch):
    from carttrack.localizers import posenet as pmod
    loc = pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **PN).fit(videos[:3])
    assert loc.selection["beta"] in (500.0, 62.5) and 1 <= loc.selection["best_epoch"] <= 3
    assert loc.selection["val_video"] == videos[2].video_id
    pred = loc.predict(videos[3])
    m = loc.localize(videos[3])
    pred2, f2 = pmod._predict_internal(loc.net, loc._inputs(videos[3]), loc._chunk)  # one pass: the same values
    assert np.array_equal(pred2, pred) and np.array_equal(f2, loc.internal_features(videos[3]))
    _check_regression(m, videos[3])
    trained = pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **PN_TRAINED).fit(videos[:3])
    _check_accuracy(trained.localize(videos[3]), videos[3], videos[:3])
    assert np.allclose(np.cos(m.heading_rad[:, 0]), pred[:, 2] / np.hypot(pred[:, 2], pred[:, 3]), atol=1e-6)
    with pytest.raises(ConfigError):
        loc.localize_tc(videos[3])
    nn = pmod.PoseNetNNLocalizer(pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **PN), k=2)
    monkeypatch.setattr(pmod, "train_posenet", lambda *a, **k: pytest.fail("retrained"))
    nn.fit(videos[:3])
    assert not nn.trained
    f = nn.query_features(videos[3])
    assert f.shape == (len(videos[3]), 16) and np.allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-5)
    _check_retrieval(nn.localize(videos[3]), videos[3], 2)
    _check_retrieval(nn.localize_tc(videos[3]), videos[3], 2)
    _check_accuracy(nn.localize(videos[3]), videos[3], videos[:3])


def test_regressors_per_frame_covariance_follows_the_1nn_disagreement(videos, tmp_path, monkeypatch):
    """With enough validation frames (the floor lowered for 24-frame videos) PoseNet and SVR POSENET
    give each frame its own covariance: the constant one scaled by the fitted factor of the frame's
    disagreement with its 1-NN reference frame; ``cov_scale="constant"`` gives the constant one."""
    from carttrack.localizers import disagreement as dis
    from carttrack.localizers import posenet as pmod
    from carttrack.localizers.svr import SVRLocalizer
    from carttrack.angles import angle_diff_rad
    from carttrack.localizers.training import xyuv_to_pose
    monkeypatch.setattr(dis, "MIN_FRAMES", 5)
    for make in (lambda **k: pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **PN, **k),
                 lambda **k: SVRLocalizer(pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **PN), "svr-posenet",
                                          seed=0, c_grid=(1.0, 10.0), gamma_grid=(0.5, 2.0), grid_samples=40, **k)):
        loc = make().fit(videos[:3])
        m = loc.localize(videos[3])
        assert m.cov.shape == (len(videos[3]), 1, 3, 3) and np.all(np.linalg.eigvalsh(m.cov[:, 0]) > 0)
        pfc = loc.per_frame_cov
        assert pfc is not None and len(pfc.index) == sum(len(v) for v in videos[:3])
        feats = loc.internal_features(videos[3]) if hasattr(loc, "internal_features") else loc._features(videos[3])
        cue = dis.cue_m(xyuv_to_pose(loc.predict(videos[3]))[0], feats, pfc.index)
        assert np.allclose(m.cov[:, 0], pfc.scale.covariances(loc.cov, cue))
        # the validation run: the validation video as its validation model saw it, against the training videos
        vm, vv, tv = loc.validation_run()
        assert vv.video_id == videos[2].video_id and [v.video_id for v in tv] == [v.video_id for v in videos[:2]]
        assert np.allclose(vm.pos_m[:, 0], vv.pos_m + loc.val_residuals[:, :2])
        assert np.allclose(angle_diff_rad(vm.heading_rad[:, 0], vv.heading_rad), loc.val_residuals[:, 2])
        assert np.allclose(vm.cov[:, 0], pfc.validation_covariances(loc.cov))
        const = make(cov_scale="constant").fit(videos[:3])
        mc = const.localize(videos[3])
        assert const.per_frame_cov is None and np.allclose(mc.cov, loc.cov)
        assert np.allclose(const.validation_run()[0].cov[:, 0], loc.cov)
        assert np.array_equal(mc.pos_m, m.pos_m) and np.array_equal(mc.heading_rad, m.heading_rad)


def test_svr_on_triplet(videos, tmp_path):
    from carttrack.localizers.svr import SVRLocalizer
    from carttrack.localizers.triplet import TripletLocalizer
    tri = TripletLocalizer(_store(tmp_path), seed=0, hidden=16, dim=8, epochs=1, batch=16, mine_top=5)
    loc = SVRLocalizer(tri, "svr-triplet", seed=0, c_grid=(1.0, 10.0), gamma_grid=(0.5, 2.0), grid_samples=60)
    loc.fit(videos[:3])
    assert set(loc.report) >= {"x", "y", "u", "v"}
    _check_regression(loc.localize(videos[3]), videos[3])
    _check_accuracy(loc.localize(videos[3]), videos[3], videos[:3])
    with pytest.raises(ConfigError):
        loc.localize_tc(videos[3])
    again = SVRLocalizer(TripletLocalizer(_store(tmp_path), seed=0, hidden=16, dim=8, epochs=1, batch=16,
                                          mine_top=5),
                         "svr-triplet", seed=0, c_grid=(1.0, 10.0), gamma_grid=(0.5, 2.0), grid_samples=60)
    again.fit(videos[:3])
    assert not again.trained and np.array_equal(again.predict(videos[3]), loc.predict(videos[3]))


def test_svr_arrays_match_sklearn():
    from sklearn.svm import SVR

    from carttrack.localizers.svr import SVRConfig, _SVRSet
    rng = np.random.default_rng(0)
    X = rng.normal(size=(80, 5)).astype(np.float32)
    Y = np.column_stack([X[:, 0] * 3, X[:, 1] - X[:, 2], np.cos(X[:, 3]), np.sin(X[:, 3])])
    params = [(10.0, 0.3)] * 4
    s = _SVRSet.fit(X, Y, params, SVRConfig())
    mu, sd = Y.mean(0), Y.std(0) + 1e-9
    ref = SVR(kernel="rbf", C=10.0, gamma=0.3, epsilon=0.1 / sd[0]).fit(X, (Y[:, 0] - mu[0]) / sd[0])
    assert np.allclose(s.predict(X)[:, 0], ref.predict(X) * sd[0] + mu[0], atol=1e-4)


def test_calibrated_cov_recovers_gaussian():
    from carttrack.localizers.training import calibrate_cov
    rng = np.random.default_rng(0)
    C = np.array([[1.0, 0.3, 0.0], [0.3, 0.5, 0.0], [0.0, 0.0, 0.04]])
    r = rng.multivariate_normal(np.zeros(3), C, size=4000)
    r[:100, :2] += 20.0  # gross errors must not blow it up
    est = calibrate_cov(r)
    assert est.shape == (3, 3) and np.allclose(est, est.T)
    assert np.allclose(np.diag(est), np.diag(C), rtol=0.35)


# --- registry ---------------------------------------------------------------------

def test_registry_names_and_unknown(tmp_path, videos):
    """Every localizer of the registry: a fresh, unfitted one of that name, whose searches
    refuse to run before fit; the temporal constraint refused by the regressors."""
    from carttrack.errors import ConfigError
    from carttrack.localizers.registry import LOCALIZER_NAMES, REGRESSION_NAMES, make_localizer
    assert set(LOCALIZER_NAMES) >= {"cnn", "fisher", "triplet", "posenet", "posenet-nn", "svr-triplet",
                                    "svr-posenet"}
    for name in LOCALIZER_NAMES:
        loc = make_localizer(name, tmp_path, k=3, seed=1)
        assert loc.name == name
        with pytest.raises(RuntimeError, match="call fit"):
            loc.localize(videos[0])
        if name in REGRESSION_NAMES:
            with pytest.raises(ConfigError, match="is a regressor"):
                loc.localize_tc(videos[0])
        else:
            with pytest.raises(RuntimeError, match="call fit"):
                loc.localize_tc(videos[0])
    with pytest.raises(ValueError, match="unknown localizer"):
        make_localizer("resnet-nn", tmp_path)


def test_triplet_finetune_last_block_smoke(videos, tmp_path):
    """The optional fine-tuning of EfficientNet-Lite0's last stage: trains, is
    deterministic in shape, and starts from the frozen descriptor."""
    import torch

    from carttrack.features import EfficientNetLite0
    from carttrack.localizers.triplet import TripletLocalizer
    from carttrack.localizers.training import EffnetStageInput, last_stage_module
    small = [Video(v.video_id, v.names[:6], v.frame[:6], v.image_paths[:6], v.pos_m[:6], v.heading_rad[:6])
             for v in videos]
    base = EfficientNetLite0()
    stage_in = EffnetStageInput(base).extract(small[3].image_paths[:2])
    assert stage_in.dtype == np.float16 and stage_in.shape[1] % (192 * 8) == 0
    glob = base.extract(small[3].image_paths[:2])
    with torch.no_grad():
        out = last_stage_module(base)(torch.from_numpy(stage_in.astype(np.float32)).view(2, 192, -1, 8)).numpy()
    assert np.allclose(out, glob, atol=2e-2)  # float16 storage of the stage input
    st = FeatureStore(base, tmp_path / "cache")
    stage_store = FeatureStore(EffnetStageInput(base), tmp_path / "cache")
    loc = TripletLocalizer(st, k=2, seed=0, epochs=1, batch=8, mine_top=4, n_hard=2, n_rand=1,
                           finetune_last_block=True, stage_store=stage_store)
    loc.fit(small[:3])
    _check_retrieval(loc.localize(small[3]), small[3], 2)


def test_fold_localizer_persists_and_reuses_fold_measurements(videos, tmp_path):
    """FoldLocalizer(persist=True): one fit serves both searches, the second instance reads
    them from CACHE/measurements (no fit: a localizer that cannot fit still answers)."""
    from carttrack.protocol import FoldLocalizer
    small = [Video(v.video_id, v.names[:5], v.frame[:5], v.image_paths[:5], v.pos_m[:5], v.heading_rad[:5])
             for v in videos]
    ms = FoldLocalizer(tmp_path, k=3, persist=True).localize_all("cnn", small[3], small[:3])
    assert set(ms) == {"nn", "tc"} and all(f.fresh for f in ms.values()) and ms["nn"].info["n_test"] == 5
    assert len(list((tmp_path / "measurements").glob("cnn-*/*.npz"))) == 2
    again = FoldLocalizer(tmp_path, k=3, persist=True)
    again._new = lambda name, real=again._new: _NoFit(real(name))
    back = again.localize_all("cnn", small[3], small[:3])
    for how in ("nn", "tc"):
        a, b = ms[how].measurements, back[how].measurements
        assert not back[how].fresh and back[how].seconds == ms[how].seconds
        assert a.names == b.names and a.source == b.source and b.cov is None
        assert np.array_equal(a.pos_m, b.pos_m) and np.array_equal(a.valid, b.valid)
        assert np.array_equal(a.ref_index, b.ref_index)


class _NoFit:
    def __init__(self, loc):
        self._loc = loc

    def __getattr__(self, name):
        if name == "fit":
            raise AssertionError("refitted although the fold's measurements are on disk")
        return getattr(self._loc, name)


