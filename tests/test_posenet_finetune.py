"""PoseNet fine-tuning EfficientNet-Lite0's top on cached stage inputs (synthetic data)."""
from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
from test_localizers_extra import _check_regression, _store, videos  # noqa: F401 - fixture

from carttrack.data import Video
from carttrack.features import EfficientNetLite0, FeatureStore, read_image_rgb


def _small(vids, n=8):
    return [Video(v.video_id, v.names[:n], v.frame[:n], v.image_paths[:n], v.pos_m[:n], v.heading_rad[:n])
            for v in vids]


def test_augment_is_deterministic_small_and_never_flips():
    from carttrack.localizers.finetune import AugmentSpec, augment_image
    w, h = 256, 144
    ramp = np.repeat(np.repeat(np.linspace(0, 255, w)[None, :, None], h, 0), 3, 2).astype(np.uint8)
    spec = AugmentSpec(scale=0.85, jitter=0.2)
    assert augment_image(ramp, "0L000020.jpg", 0, 0, spec) is ramp
    a = augment_image(ramp, "0L000020.jpg", 1, 0, spec)
    assert a.shape == ramp.shape and a.dtype == np.uint8
    assert np.array_equal(a, augment_image(ramp, "0L000020.jpg", 1, 0, spec))
    assert not np.array_equal(a, augment_image(ramp, "0L000020.jpg", 2, 0, spec))
    assert not np.array_equal(a, augment_image(ramp, "0L000040.jpg", 1, 0, spec))
    for k in range(1, 20):  # left stays left: the column means keep increasing (no mirror)
        col = augment_image(ramp, f"0L{20 * k:06d}.jpg", k, 3, spec).astype(float).mean(axis=(0, 2))
        assert col[-1] > col[0] + 100 and np.all(np.diff(col) >= -3)
        # a crop of side >= 0.85: the visible ramp spans at least 85% of the original's
        assert (col[-1] - col[0]) >= 0.8 * 255 * 0.85 * (1 - 0.2)
    with pytest.raises(ValueError, match="aug_scale"):
        AugmentSpec(scale=0.2)


def test_stage_input_matches_torch_and_the_top_reproduces_the_frozen_descriptor(videos, tmp_path):  # noqa: F811
    import torch

    from carttrack.localizers.finetune import StageInputExtractor, make_finetune_net
    base = EfficientNetLite0(backend="torch")
    paths = videos[0].image_paths[:3]
    for block in (15, 11):
        ex = StageInputExtractor(block, 0, base=base, cache_dir=tmp_path / "cache")
        got = ex.extract(paths)
        assert got.dtype == np.float16 and got.shape == (3, ex.dim) and ex.dim == int(np.prod(ex.shape))
        ref = ex.torch_maps(np.stack([read_image_rgb(p) for p in paths])).reshape(3, -1)
        assert np.max(np.abs(got - ref)) <= 2e-3 * np.max(np.abs(ref)) + 1e-2
        assert any((tmp_path / "cache" / "models" / "onnx").glob(f"{ex.name}-*.onnx"))
        net = make_finetune_net(base.model(), block, ex.shape, 8, 16, 0.0, [0, 0], [1, 1]).eval()
        with torch.no_grad():
            maps = net.backbone(torch.from_numpy(got.astype(np.float32))).mean(dim=(2, 3)).numpy()
        full = base.feature_maps(np.stack([read_image_rgb(p) for p in paths])).mean(dim=(2, 3)).numpy()
        assert np.allclose(maps, full, atol=2e-2 * np.abs(full).max())
    with pytest.raises(ValueError, match="finetune_from"):
        StageInputExtractor(7)


FT = dict(finetune_from=15, hidden=16, reduce_ch=4, epochs=2, batch=8, betas=(62.5,), aug_variants=1)


def test_posenet_finetune_trains_caches_and_is_deterministic(videos, tmp_path, monkeypatch):  # noqa: F811
    from carttrack.localizers import posenet as pmod
    small = _small(videos)
    loc = pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **FT).fit(small[:3])
    assert loc.trained and loc.train_cpu_s > 0 and loc.train_wall_s > 0
    assert loc.selection["beta"] == 62.5 and 1 <= loc.selection["best_epoch"] <= 2
    assert len(loc.stage_stores) == 2 and loc.train_params()["stage_features"][1]["variant"] == 1
    _check_regression(loc.localize(small[3]), small[3])
    f = loc.internal_features(small[3])
    assert f.shape == (len(small[3]), 16) and np.allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-5)
    # one pass of the fine-tuned top (the same chunks) gives the prediction and the internal features, bit for bit
    pred2, f2 = pmod._predict_internal(loc.net, loc._inputs(small[3]), loc._chunk)
    assert np.array_equal(pred2, loc.predict(small[3])) and np.array_equal(f2, f)
    # the stage inputs are cached entries of the feature cache, one per variant
    assert {p.name.split("-")[2] for p in (tmp_path / "cache" / "features").iterdir()} >= {"b15"}
    # a second fit loads the cached model
    monkeypatch.setattr(pmod, "train_finetune", lambda *a, **k: pytest.fail("retrained"))
    again = pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **FT).fit(small[:3])
    assert not again.trained and np.array_equal(again.predict(small[3]), loc.predict(small[3]))
    monkeypatch.undo()
    # deterministic for a seed: a fresh cache trains the same model
    fresh = pmod.PoseNetLocalizer(_store(tmp_path / "other"), seed=0, **FT).fit(small[:3])
    assert fresh.trained and np.array_equal(fresh.predict(small[3]), loc.predict(small[3]))
    # every training parameter is in the key
    keys = {pmod.PoseNetLocalizer(_store(tmp_path), seed=s, **dict(FT, **kw)).source
            for s, kw in [(0, {}), (1, {}), (0, {"finetune_lr": 1e-3}), (0, {"aug_variants": 2}),
                          (0, {"aug_jitter": 0.1}), (0, {"finetune_from": 11}), (0, {"reduce_ch": 8}),
                          (0, {"lr_schedule": "constant"})]}
    assert len(keys) == 8


def test_frozen_posenet_keeps_its_cache_key():
    """The fine-tuning fields do not enter the frozen head's key (its cached models stay valid)."""
    from carttrack.localizers.posenet import FINETUNE_KEYS, FROZEN_HEAD, PoseNetConfig, cfg_key
    d = asdict(PoseNetConfig(**FROZEN_HEAD))
    assert cfg_key(PoseNetConfig(**FROZEN_HEAD)) == {k: v for k, v in d.items()
                                                     if k not in FINETUNE_KEYS + ("lr_schedule",)}
    assert cfg_key(PoseNetConfig())["finetune_from"] == 15


def test_constant_lr_schedule_keeps_the_cached_keys_and_others_enter_them():
    """The keys of the models cached before ``lr_schedule`` existed (hashes pinned from
    the code before it), for the frozen head and the fine-tuned 15-epoch configuration,
    and the default's (25 epochs, cosine: the models benchmarked on all five folds)."""
    from carttrack.cache import stable_hash
    from carttrack.localizers.posenet import FINETUNED_E15, FROZEN_HEAD, PoseNetConfig, cfg_key
    ft = dict(finetune_from=15, hidden=512, epochs=15, betas=(62.5,))
    assert stable_hash(cfg_key(PoseNetConfig(**FROZEN_HEAD))) == "ee0ed595440b6701"  # the default until 2026-12-16
    assert stable_hash(cfg_key(PoseNetConfig(**FINETUNED_E15))) == "0f5a7407a63342b5"  # ... until 2026-12-17
    assert stable_hash(cfg_key(PoseNetConfig(lr_schedule="constant", **ft))) == "0f5a7407a63342b5"
    assert stable_hash(cfg_key(PoseNetConfig())) == "faf8c034a2914c3e"  # the default = the benchmarked models
    assert cfg_key(PoseNetConfig())["lr_schedule"] == "cosine" and PoseNetConfig().epochs == 25
    assert cfg_key(PoseNetConfig(**dict(ft, epochs=25)))["lr_schedule"] == "cosine"
    assert cfg_key(PoseNetConfig(**{**FROZEN_HEAD, "lr_schedule": "cosine"}))["lr_schedule"] == "cosine"
    with pytest.raises(ValueError, match="lr_schedule must be one of constant, cosine"):
        PoseNetConfig(lr_schedule="linear")


def test_cosine_schedule_decays_over_epochs_and_the_retrain_follows_it(caplog):
    """Cosine: epoch e runs at lr (1 + cos(pi e / epochs)) / 2 (both groups), with the horizon
    ``cfg.epochs`` also for a shorter run; the first epoch is the constant-rate one."""
    import logging
    import math

    from carttrack.localizers.posenet import PoseNetConfig, train_finetune
    base = EfficientNetLite0(backend="torch")
    shape = (192, 4, 8)  # the block-15 input of 256 x 144 frames
    rng = np.random.default_rng(0)
    X = [rng.normal(size=(12, int(np.prod(shape)))).astype(np.float16)]
    Y = np.column_stack([rng.normal(size=(12, 2)) * 5, np.cos(np.arange(12)), np.sin(np.arange(12))])
    kw = dict(finetune_from=15, hidden=8, reduce_ch=2, batch=6, betas=(62.5,), epochs=3, threads=1)

    def run(schedule, epochs):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="carttrack.localizers.posenet"):
            st, _ = train_finetune(X, Y, 62.5, PoseNetConfig(lr_schedule=schedule, **kw), 0, epochs,
                                   base.model(), shape)
        lrs = [r.getMessage().split(" lr ")[1].split("/") for r in caplog.records if " lr " in r.getMessage()]
        return st, [(float(a), float(b)) for a, b in lrs]

    cos3, lrs = run("cosine", 3)
    want = [(1 + math.cos(math.pi * e / 3)) / 2 for e in range(3)]  # 1, 0.75, 0.25
    assert np.allclose(lrs, [(1e-4 * f, 1e-3 * f) for f in want], rtol=1e-2)
    cos2, lrs2 = run("cosine", 2)   # the final retrain for best_epoch = 2 of a 3-epoch run
    assert np.allclose(lrs2, lrs[:2], rtol=1e-9)
    const3, lrs_c = run("constant", 3)
    assert lrs_c == []  # no schedule: the message carries no rates
    const1, _ = run("constant", 1)
    cos1, _ = run("cosine", 1)
    assert all(np.array_equal(const1[k], cos1[k]) for k in const1)          # epoch 1: the same rate
    assert not all(np.array_equal(const3[k], cos3[k]) for k in const3)      # the schedule is not ignored
    again, _ = run("cosine", 3)
    assert all(np.array_equal(again[k], cos3[k]) for k in cos3)             # deterministic


def test_frozen_head_takes_the_schedule_too():
    from carttrack.localizers.posenet import PoseNetConfig, train_posenet
    rng = np.random.default_rng(1)
    X = rng.normal(size=(40, 6))
    Y = np.column_stack([X[:, :2] * 3, np.cos(X[:, 2]), np.sin(X[:, 2])])
    kw = dict(hidden=8, batch=8, epochs=4, finetune_from=None)
    c1, _ = train_posenet(X, Y, 62.5, PoseNetConfig(lr_schedule="constant", **kw), 0, 1)
    s1, _ = train_posenet(X, Y, 62.5, PoseNetConfig(lr_schedule="cosine", **kw), 0, 1)
    c4, _ = train_posenet(X, Y, 62.5, PoseNetConfig(lr_schedule="constant", **kw), 0, 4)
    s4, _ = train_posenet(X, Y, 62.5, PoseNetConfig(lr_schedule="cosine", **kw), 0, 4)
    assert all(np.array_equal(c1[k], s1[k]) for k in c1)
    assert not all(np.array_equal(c4[k], s4[k]) for k in c4)


def test_svr_on_finetuned_posenet(videos, tmp_path):  # noqa: F811
    from carttrack.localizers.posenet import PoseNetLocalizer
    from carttrack.localizers.svr import SVRLocalizer
    small = _small(videos)
    pn = PoseNetLocalizer(_store(tmp_path), seed=0, **FT)
    loc = SVRLocalizer(pn, "svr-posenet", seed=0, c_grid=(1.0,), gamma_grid=(1.0,), grid_samples=16).fit(small[:3])
    _check_regression(loc.localize(small[3]), small[3])
    assert isinstance(pn.stage_stores[0], FeatureStore)


def test_integrated_autocorrelation_and_cov_methods():
    from carttrack.localizers.training import calibrate_cov, integrated_autocorr_frames
    rng = np.random.default_rng(0)
    iid = rng.normal(size=(4000, 3))
    assert 1.0 <= integrated_autocorr_frames(iid) < 1.3
    ar = np.zeros((4000, 3))
    for t in range(1, 4000):  # AR(1), phi = 0.9: tau = (1 + phi) / (1 - phi) = 19
        ar[t] = 0.9 * ar[t - 1] + rng.normal(size=3)
    tau = integrated_autocorr_frames(ar)
    assert 13 < tau < 25
    full = calibrate_cov(ar, method="full")
    assert np.allclose(calibrate_cov(ar, method="decorrelated") - np.diag([1e-4, 1e-4, 1e-5]),
                       (full - np.diag([1e-4, 1e-4, 1e-5])) * tau)
    heavy = np.concatenate([iid, rng.normal(0, 20, (200, 3))])
    assert np.all(np.diag(calibrate_cov(heavy, method="mcd")) < np.diag(calibrate_cov(heavy, method="full")) / 5)
    with pytest.raises(ValueError, match="covariance calibration"):
        calibrate_cov(iid, method="nope")


def test_cov_method_renames_the_source_not_the_model(videos, tmp_path, monkeypatch):  # noqa: F811
    from carttrack.localizers import posenet as pmod
    from test_localizers_extra import PN
    a = pmod.PoseNetLocalizer(_store(tmp_path), seed=0, **PN).fit(videos[:3])
    monkeypatch.setattr(pmod, "train_posenet", lambda *a, **k: pytest.fail("retrained"))
    b = pmod.PoseNetLocalizer(_store(tmp_path), seed=0, cov_method="decorrelated", **PN).fit(videos[:3])
    assert a.source != b.source and np.array_equal(a.predict(videos[3]), b.predict(videos[3]))
    assert len(a.val_residuals) == len(videos[2]) and not np.allclose(a.cov, b.cov)
    with pytest.raises(ValueError, match="cov_method"):
        pmod.PoseNetLocalizer(_store(tmp_path), cov_method="nope")
