"""Speed work of issue 17: memoised file digests, exact re-scoring of the compact index."""
from __future__ import annotations

import os

import numpy as np
import pytest

import carttrack.cache as cache
from carttrack.cache import hash_files


def _count_reads(monkeypatch):
    reads = []
    real = cache._read_input

    def spy(path, what="file"):
        reads.append(os.fspath(path))
        return real(path, what)

    monkeypatch.setattr(cache, "_read_input", spy)
    return reads


def test_file_digests_are_memoised_and_a_changed_file_is_hashed_again(tmp_path, monkeypatch):
    reads = _count_reads(monkeypatch)
    a, b = tmp_path / "a.jpg", tmp_path / "b.jpg"
    a.write_bytes(b"first image")
    b.write_bytes(b"second image")
    h1 = hash_files([a, b])
    assert len(reads) == 2
    assert hash_files([a, b]) == h1 and len(reads) == 2  # memoised: no read
    # same size, new bytes, mtime forced back to the old value: ctime still changes
    st = os.stat(a)
    a.write_bytes(b"FIRST IMAGE")
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns))
    h2 = hash_files([a, b])
    assert reads[2:] == [os.fspath(a)] and h2 != h1
    # replaced by another file (new inode)
    c = tmp_path / "c.jpg"
    c.write_bytes(b"first image")
    os.replace(c, a)
    assert hash_files([a, b]) == h1 and reads[3:] == [os.fspath(a)]
    # the key does not depend on the memo
    cache._FILE_DIGESTS.clear()
    assert hash_files([a, b]) == h1


def test_missing_file_is_a_data_error_even_after_memoising(tmp_path):
    from carttrack.errors import DataError
    a = tmp_path / "a.jpg"
    a.write_bytes(b"x")
    hash_files([a])
    a.unlink()
    with pytest.raises(DataError, match="a.jpg: file is missing"):
        hash_files([a])


def _exact_index(n=400, d=32, seed=0):
    from carttrack.localizers.retrieval import RetrievalIndex
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, d)).astype(np.float32)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    # poses on a line 0.5 m apart: a 4 m window holds ~17 references
    return RetrievalIndex(f, np.c_[0.5 * np.arange(n), np.zeros(n)], np.zeros(n), [str(i) for i in range(n)],
                          np.zeros(n, int))


def test_exact_rows_read_across_parts():
    from carttrack.localizers.retrieval import ExactRows
    a, b = np.arange(12, dtype=np.float32).reshape(4, 3), 100 + np.arange(6, dtype=np.float32).reshape(2, 3)
    rows = ExactRows([a, b])
    idx = np.array([[5, 0], [3, 4]])
    np.testing.assert_array_equal(rows.take(idx), np.concatenate([a, b])[idx])
    assert len(rows) == 6 and rows.nbytes == a.nbytes + b.nbytes and not rows.mapped


def test_rescoring_gives_the_exact_ranking_and_the_exact_temporal_constraint():
    """A coarse compact index (PCA to 4 of 32 dimensions) ranks differently from the
    exact one; with its best candidates re-scored exactly, 1-NN and the 4 m search are
    the exact index's."""
    from carttrack.localizers.retrieval import CompactIndex, ExactRows, IndexSpec, temporal_constraint
    ex = _exact_index()
    rng = np.random.default_rng(1)
    q = ex.features[rng.integers(0, len(ex), 60)] + rng.normal(0, 0.15, (60, 32)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    coarse = CompactIndex.from_exact(ex, IndexSpec("pca4-f16"))
    i_ex, s_ex = ex.top_k(q, 5)
    i_c, _ = coarse.top_k(q, 5)
    assert np.mean(i_c[:, 0] != i_ex[:, 0]) > 0.3  # the coarse index alone is wrong often
    names, t = [str(i) for i in range(len(q))], np.arange(len(q), dtype=float)
    tc_ex = temporal_constraint(ex, q, names, t, 4.0, 5)
    tc_c = temporal_constraint(coarse, q, names, t, 4.0, 5)
    assert not np.array_equal(tc_ex.ref_index[:, 0], tc_c.ref_index[:, 0])
    res = CompactIndex.from_exact(ex, IndexSpec("pca4-f16")).with_exact(ExactRows([ex.features[:150],
                                                                                     ex.features[150:]]), 400)
    i_r, s_r = res.top_k(q, 5)
    np.testing.assert_array_equal(i_r, i_ex)
    np.testing.assert_allclose(s_r, s_ex, atol=1e-6)
    tc_r = temporal_constraint(res, q, names, t, 4.0, 5)
    np.testing.assert_array_equal(tc_r.ref_index, tc_ex.ref_index)
    np.testing.assert_array_equal(tc_r.valid, tc_ex.valid)
    np.testing.assert_allclose(tc_r.score, tc_ex.score, atol=1e-6)
    with pytest.raises(ValueError, match="exact rows for 10 references"):
        res.with_exact(ExactRows([ex.features[:10]]))


def test_npz_member_memmap_and_mapped_store_features(tmp_path, tiny_dataset):
    from carttrack.cache import atomic_save_npz
    from carttrack.data import load_dataset
    from carttrack.features import FeatureStore, npz_member_memmap
    from carttrack.localizers.retrieval import RetrievalLocalizer
    from conftest import FakeExtractor
    a = np.arange(60, dtype=np.float32).reshape(20, 3)
    atomic_save_npz(tmp_path / "x.npz", names=np.array(["a"] * 20), features=a)
    m = npz_member_memmap(tmp_path / "x.npz", "features")
    assert isinstance(m, np.memmap) and np.array_equal(m, a)
    np.savez_compressed(tmp_path / "z.npz", features=a)
    with pytest.raises(ValueError, match="compressed"):
        npz_member_memmap(tmp_path / "z.npz", "features")
    ds = load_dataset(tiny_dataset)
    refs = [ds.video(1), ds.video(2)]
    store = FeatureStore(FakeExtractor(), tmp_path / "cache")
    loc = RetrievalLocalizer(store, k=3, index="sq4").fit(refs)
    rows = loc.index.exact_rows
    assert rows.mapped and rows.nbytes == 0
    np.testing.assert_array_equal(rows.take(np.arange(len(rows))),
                                  np.concatenate([store.video_features(r) for r in refs]))
    exact = RetrievalLocalizer(store, k=3, index="exact").fit(refs).localize(ds.video(0))
    got = loc.localize(ds.video(0))  # ties (the tiny set repeats images) may swap: compare the scores
    np.testing.assert_allclose(got.score, exact.score, atol=1e-6)
    n1 = len(refs[0])  # videos 1 and 2 repeat each frame's image: the tie may go either way, the frame may not
    np.testing.assert_array_equal(got.ref_index[:, 0] % n1, exact.ref_index[:, 0] % n1)
    # no cache: the rows stay in memory, same result
    mem = RetrievalLocalizer(FeatureStore(FakeExtractor(), None), k=3, index="sq4").fit(refs)
    assert not mem.index.exact_rows.mapped
    np.testing.assert_allclose(mem.localize(ds.video(0)).score, exact.score, atol=1e-6)


def test_local_features_are_read_by_rows_from_their_cache_entry(tmp_path):
    """Cached local features are read from their entry on demand (FileRows: os.pread,
    not a memory map, whose touched pages would count in the process's memory)."""
    import cv2

    from carttrack.geometry.local_features import FileRows, LocalFeatureStore
    rng = np.random.default_rng(0)
    paths = []
    for i in range(3):
        p = tmp_path / f"{i}.png"
        cv2.imwrite(str(p), cv2.GaussianBlur((rng.random((144, 256)) * 255).astype(np.uint8), (3, 3), 0))
        paths.append(p)
    names = [p.name for p in paths]
    fresh = LocalFeatureStore(cache_dir=None).features(paths, names)
    assert isinstance(fresh.descriptors, np.ndarray)
    written = LocalFeatureStore(cache_dir=tmp_path / "c").features(paths, names)  # computed, written, mapped
    again = LocalFeatureStore(cache_dir=tmp_path / "c").features(paths, names)    # loaded, checked, mapped
    for fs in (written, again):
        assert isinstance(fs.descriptors, FileRows) and isinstance(fs.keypoints_px, FileRows)
        np.testing.assert_array_equal(fs.descriptors, fresh.descriptors)
        np.testing.assert_array_equal(fs.keypoints_px, fresh.keypoints_px)
        np.testing.assert_array_equal(fs.offsets, fresh.offsets)
