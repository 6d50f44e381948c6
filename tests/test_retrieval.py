import numpy as np
import pytest

from carttrack.data import load_dataset
from carttrack.features import FeatureStore
from carttrack.localizers.retrieval import RetrievalIndex, RetrievalLocalizer, temporal_constraint
from conftest import FakeExtractor


def _index():
    # references on a line x = 0..9, features = one-hot of position
    n = 10
    f = np.eye(n, dtype=np.float32)
    return RetrievalIndex(f, np.c_[np.arange(n, dtype=float), np.zeros(n)], np.zeros(n),
                          [f"{i}" for i in range(n)], np.zeros(n, int))


def test_top_k_order():
    idx = _index()
    q = np.zeros((1, 10), np.float32)
    q[0, [3, 7, 1]] = [0.9, 0.5, 0.7]
    i, s = idx.top_k(q, 3)
    assert i.tolist() == [[3, 1, 7]]
    np.testing.assert_allclose(s, [[0.9, 0.7, 0.5]], rtol=1e-6)


def test_temporal_constraint_rejects_far_match():
    idx = _index()
    q = np.zeros((3, 10), np.float32)
    q[0, 0] = 1.0                    # frame 0 at x=0
    q[1, 9], q[1, 2] = 1.0, 0.5      # frame 1: best match x=9 (too far), next x=2
    q[2, 9] = 1.0
    m = temporal_constraint(idx, q, ["a", "b", "c"], np.arange(3.0), radius_m=4.0, k=2)
    # frame 1 keeps the best match within 4 m of frame 0's (x=2, not x=9); frame 2 matches
    # nothing within 4 m of x=2 (similarity 0 everywhere there): the first reference in range
    assert m.pos_m[:, 0, 0].tolist() == [0.0, 2.0, 0.0]
    np.testing.assert_allclose(m.score[:, 0], [1.0, 0.5, 0.0])
    assert np.all(np.abs(np.diff(m.pos_m[:, 0, 0])) <= 4.0)
    # without the constraint frame 1 jumps to x=9
    i, _ = idx.top_k(q, 1)
    assert i[1, 0] == 9


def test_localizer_on_tiny_dataset(tmp_path, tiny_dataset):
    ds = load_dataset(tiny_dataset)
    ex = FakeExtractor()
    loc = RetrievalLocalizer(FeatureStore(ex, tmp_path / "cache"), k=3)
    loc.fit([ds.video(1), ds.video(2)])
    m = loc.localize(ds.video(0))
    assert m.pos_m.shape == (12, 3, 2) and m.valid.all()
    assert np.all(np.diff(m.score, axis=1) <= 1e-6)  # best first
    # identical textures for identical poses: rank 0 is the right place (within the 1 cm video offset)
    err = np.hypot(*(m.pos_m[:, 0] - ds.video(0).pos_m).T)
    assert err.max() < 0.05
    assert m.source.startswith("retrieval:fake-")


def test_feature_cache_reused(tmp_path, tiny_dataset):
    ds = load_dataset(tiny_dataset)
    ex = FakeExtractor()
    store = FeatureStore(ex, tmp_path / "cache")
    a = store.video_features(ds.video(1))
    b = store.video_features(ds.video(1))
    assert ex.calls == 1
    np.testing.assert_array_equal(a, b)
    files = list((tmp_path / "cache").rglob("*.npz"))
    assert len(files) == 1
    # a changed image invalidates the entry; the data folder is never written
    before = {p: p.stat().st_mtime_ns for p in tiny_dataset.rglob("*")}
    from conftest import write_image
    write_image(ds.video(1).image_paths[0], 999)
    store.video_features(ds.video(1))
    assert ex.calls == 2
    after = {p for p in tiny_dataset.rglob("*")}
    assert after == set(before)


def test_effnet_extractor_real_weights(tmp_path, tiny_dataset):
    """The shipped ImageNet weights load offline and give unit 1280-D descriptors."""
    from carttrack.features import EfficientNetLite0
    ds = load_dataset(tiny_dataset)
    v = ds.video(0)
    f = EfficientNetLite0(batch_size=2).extract(v.image_paths[:3], v.names[:3])
    assert f.shape == (3, 1280) and f.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, rtol=1e-5)
    f2 = EfficientNetLite0(batch_size=3).extract(v.image_paths[:3], v.names[:3])
    np.testing.assert_allclose(f, f2, atol=1e-5)  # batch size does not change the output


def test_unfitted_localizer_errors(tmp_path):
    loc = RetrievalLocalizer(FeatureStore(FakeExtractor(), tmp_path), k=1)
    with pytest.raises(RuntimeError):
        loc.localize(None)
