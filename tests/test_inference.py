"""The CNN on ONNX Runtime: same descriptors as PyTorch, same cache key, exported once
into the cache (atomically), rejected with one clear error when it cannot be made or
does not match."""
import numpy as np
import pytest

from carttrack import inference
from carttrack.data import load_dataset
from carttrack.errors import CarttrackError
from carttrack.features import EfficientNetLite0, FeatureStore, read_image_rgb
from carttrack.inference import ModelExportError


@pytest.fixture(scope="module")
def model_cache(tmp_path_factory):
    """One export for the module (a few seconds), in its own cache."""
    cache = tmp_path_factory.mktemp("onnx_cache")
    inference._VERIFIED.clear()  # a real export here, even if an earlier test of the session exported
    EfficientNetLite0(cache_dir=cache).session()
    return cache


def _onnx_files(cache):
    return sorted((cache / "models" / "onnx").glob("*.onnx"))


def test_onnx_matches_torch_and_keeps_the_key(model_cache, tiny_dataset):
    v = load_dataset(tiny_dataset).video(0)
    onnx = EfficientNetLite0(cache_dir=model_cache)
    torch_ = EfficientNetLite0(backend="torch")
    a = onnx.extract(v.image_paths[:5], v.names[:5])
    b = torch_.extract(v.image_paths[:5], v.names[:5])
    assert a.shape == (5, 1280) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, rtol=1e-5)
    assert np.max(np.abs(a - b)) <= inference.VERIFY_ATOL
    # random images too (not only the verification batch)
    rng = np.random.default_rng(3)
    x = rng.integers(0, 256, (3, 144, 256, 3), dtype=np.uint8)
    pa, pb = onnx.pooled(x), torch_.pooled(x)
    np.testing.assert_allclose(pa, pb, atol=1e-4 * np.abs(pb).max())
    # the backend is not in the cache key: features cached by one are reused by the other
    assert onnx.params == torch_.params
    assert FeatureStore(onnx, model_cache).folder() == FeatureStore(torch_, model_cache).folder()


def test_batch_size_does_not_change_onnx_output(model_cache, tiny_dataset):
    v = load_dataset(tiny_dataset).video(1)
    a = EfficientNetLite0(cache_dir=model_cache, batch_size=1).extract(v.image_paths[:4], v.names[:4])
    b = EfficientNetLite0(cache_dir=model_cache, batch_size=3).extract(v.image_paths[:4], v.names[:4])
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_model_exported_once_into_the_cache(model_cache, monkeypatch):
    files = _onnx_files(model_cache)
    assert len(files) == 1 and not list((model_cache / "models" / "onnx").glob(".*.tmp"))

    def no_export(_):
        raise AssertionError("exported again although the model is cached")
    monkeypatch.setattr(inference, "export_onnx", no_export)
    EfficientNetLite0(cache_dir=model_cache).session()
    # the file name is keyed by the weights hash (the extractor's params) and the versions
    assert inference.model_key(EfficientNetLite0().params) in files[0].name


def test_a_new_cache_gets_the_model_this_process_verified_without_exporting(model_cache, tmp_path, monkeypatch):
    data = _onnx_files(model_cache)[0].read_bytes()
    exports = []
    monkeypatch.setattr(inference, "_VERIFIED", {})
    monkeypatch.setattr(inference, "export_onnx", lambda _: exports.append(1) or data)
    EfficientNetLite0(cache_dir=tmp_path / "a").session()  # exported (the fixture's bytes) and verified
    EfficientNetLite0(cache_dir=tmp_path / "b").session()  # a new cache: the verified bytes, no export
    assert len(exports) == 1
    (a,), (b,) = _onnx_files(tmp_path / "a"), _onnx_files(tmp_path / "b")
    assert a.name == b.name and a.read_bytes() == b.read_bytes() == data
    assert not list(b.parent.glob(".*.tmp"))


def _reuse_export(monkeypatch, model_cache):
    """Export = the module's exported bytes (the real exporter is tested once, in the fixture)."""
    data = _onnx_files(model_cache)[0].read_bytes()
    monkeypatch.setattr(inference, "export_onnx", lambda _: data)


def test_damaged_cached_model_is_exported_again(model_cache, tmp_path, caplog, monkeypatch):
    _reuse_export(monkeypatch, model_cache)
    cache = tmp_path / "c"
    (cache / "models" / "onnx").mkdir(parents=True)
    path = cache / "models" / "onnx" / _onnx_files(model_cache)[0].name
    path.write_bytes(b"not a model")
    inference._VERIFIED.clear()
    EfficientNetLite0(cache_dir=cache).session()
    assert "exporting again" in caplog.text
    assert path.stat().st_size > 10 ** 6


def test_mismatching_export_is_rejected_and_not_cached(model_cache, tmp_path, monkeypatch):
    _reuse_export(monkeypatch, model_cache)
    monkeypatch.setattr(inference, "_VERIFIED", {})  # nothing verified by this process yet: it exports
    real = inference.run_session
    monkeypatch.setattr(inference, "run_session", lambda s, b: real(s, b) + 0.05)
    with pytest.raises(ModelExportError, match="differs from PyTorch") as e:
        EfficientNetLite0(cache_dir=tmp_path).session()
    assert isinstance(e.value, CarttrackError) and "\n" not in str(e.value)
    assert not (tmp_path / "models" / "onnx").exists() or not _onnx_files(tmp_path)


def test_export_failure_is_one_clear_error(tmp_path, monkeypatch):
    import torch

    def broken(*a, **k):
        raise RuntimeError("unsupported operator aten::foo\nlong traceback text")
    monkeypatch.setattr(torch.onnx, "export", broken)
    monkeypatch.setattr(inference, "_VERIFIED", {})
    with pytest.raises(ModelExportError) as e:
        EfficientNetLite0(cache_dir=tmp_path).session()
    msg = str(e.value)
    assert "cannot export effnet-lite0 to ONNX" in msg and "aten::foo" in msg and "\n" not in msg


def test_unknown_backend_rejected():
    with pytest.raises(ValueError, match="unknown backend"):
        EfficientNetLite0(backend="tensorrt")


def test_verification_batch_is_seeded():
    a, b = inference.verification_batch((256, 144)), inference.verification_batch((256, 144))
    assert a.shape == (inference.VERIFY_IMAGES, 144, 256, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)


def test_streams_give_the_same_descriptors_bit_for_bit(model_cache, tiny_dataset, monkeypatch):
    """Batches run side by side from 2 (3) Python threads on one 1-thread session give
    exactly the descriptors of one stream on a 2-thread session (the default layout), in
    order, with more batches than are in flight and a ragged last one."""
    import carttrack.features as features
    monkeypatch.setattr(features.os, "cpu_count", lambda: 4)  # streams are capped at the CPUs
    v = load_dataset(tiny_dataset).video(0)
    n = 11
    assert len(v) >= n
    paths, names = v.image_paths[:n], v.names[:n]
    for bs in (1, 2):
        two = EfficientNetLite0(cache_dir=model_cache, batch_size=bs, threads=1, streams=2)
        assert (two.threads, two.streams) == (1, 2)
        before = EfficientNetLite0(cache_dir=model_cache, batch_size=bs)
        assert (before.threads, before.streams) == (2, 1)  # the default layout
        assert EfficientNetLite0(threads=1).streams == 1  # a caller's own thread budget: one stream
        assert EfficientNetLite0(streams=2).threads == 1  # streams without a thread count: 1 thread each
        three = EfficientNetLite0(cache_dir=model_cache, batch_size=bs, threads=1, streams=3)
        a = before.extract(paths, names)
        assert np.all(np.isfinite(a)) and len({r.tobytes() for r in a}) == n  # n distinct rows
        for ex in (two, three):
            b = ex.extract(paths, names)
            assert b.shape == (n, 1280)
            np.testing.assert_array_equal(a, b)
        # each row is its own image's: the same batch extracted alone
        np.testing.assert_array_equal(before.extract(paths[8:8 + bs], names[8:8 + bs]), a[8:8 + bs])


def test_streams_are_capped_at_the_cpus_and_checked(monkeypatch):
    import carttrack.features as features
    monkeypatch.setattr(features.os, "cpu_count", lambda: 1)
    assert EfficientNetLite0(streams=2).streams == 1
    with pytest.raises(ValueError, match="streams must be at least 1"):
        EfficientNetLite0(streams=0)
    with pytest.raises(ValueError, match="ONNX Runtime only"):
        EfficientNetLite0(backend="torch", streams=2)


def test_a_bad_image_in_a_stream_is_one_clear_error(model_cache, tiny_dataset, tmp_path, monkeypatch):
    import carttrack.features as features
    from carttrack.errors import DataError
    monkeypatch.setattr(features.os, "cpu_count", lambda: 4)
    v = load_dataset(tiny_dataset).video(0)
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not a jpeg")
    paths = list(v.image_paths[:6]) + [bad] + list(v.image_paths[6:9])
    names = list(v.names[:6]) + ["broken.jpg"] + list(v.names[6:9])
    with pytest.raises(DataError) as e:
        EfficientNetLite0(cache_dir=model_cache, batch_size=2).extract(paths, names)
    assert "broken.jpg" in str(e.value) and "does not decode" in str(e.value) and "\n" not in str(e.value)


def test_sessions_spin_by_default_and_block_on_request(model_cache, tiny_dataset):
    """The CNN session's intra-op threads spin between ops unless asked to block (the
    measured default, results_speed.md); both give the same descriptors bit for bit."""
    model = _onnx_files(model_cache)[0]
    key = "session.intra_op.allow_spinning"
    spin, block = inference.make_session(model, 2), inference.make_session(model, 2, spinning=False)
    assert spin.get_session_options().get_session_config_entry(key) == "1"
    assert block.get_session_options().get_session_config_entry(key) == "0"
    ex = EfficientNetLite0(cache_dir=model_cache)
    assert ex.session().get_session_options().get_session_config_entry(key) == "1"
    v = load_dataset(tiny_dataset).video(0)
    x = np.stack([read_image_rgb(p, n, ex.size_wh) for p, n in zip(v.image_paths[:3], v.names[:3])])
    np.testing.assert_array_equal(inference.run_session(spin, x), inference.run_session(block, x))
