"""SIFT of several images side by side: the same features, in the same order, as one thread."""
import cv2
import numpy as np

from carttrack.geometry.local_features import SiftExtractor


def _images(tmp_path, n=7):
    rng = np.random.default_rng(11)
    paths = []
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (144, 256)).astype(np.uint8), (5, 5), 1.5)
        cv2.rectangle(img, (20 + 5 * i, 30), (90 + 3 * i, 100), 255, -1)
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return paths


def test_threaded_extraction_equals_one_thread(tmp_path):
    paths = _images(tmp_path)
    names = [p.name for p in paths]
    one = SiftExtractor().extract(paths, names, threads=1)
    two = SiftExtractor().extract(paths, names, threads=2)
    three = SiftExtractor().extract(paths, names, threads=3)
    assert one.names == two.names == three.names == tuple(names)
    assert len(one.keypoints_px) > 50 * len(paths)
    for other in (two, three):
        assert np.array_equal(one.offsets, other.offsets)
        assert np.array_equal(one.keypoints_px, other.keypoints_px)
        assert np.array_equal(one.descriptors, other.descriptors)
    # and image by image, as detect() gives it
    ex = SiftExtractor()
    for i, p in enumerate(paths):
        k, d = ex.detect(ex.read_grey(p))
        kk, dd = two.get(i)
        assert np.array_equal(k, kk) and np.array_equal(d, dd)


def test_file_rows_read_like_the_array(tmp_path):
    from carttrack.geometry.local_features import FileRows, npz_member_rows
    rng = np.random.default_rng(5)
    a = rng.integers(0, 256, (37, 128)).astype(np.uint8)
    k = rng.random((37, 2)).astype(np.float32)
    np.savez(tmp_path / "x.npz", descriptors=a, keypoints_px=k)
    r = npz_member_rows(tmp_path / "x.npz", "descriptors")
    q = npz_member_rows(tmp_path / "x.npz", "keypoints_px")
    assert isinstance(r, FileRows) and r.shape == a.shape and r.dtype == a.dtype and len(r) == 37 and r.nbytes == 0
    for sl in (slice(0, 5), slice(10, 37), slice(36, 40), slice(5, 5), slice(None, 3), slice(-2, None), slice(0, 9, 2)):
        assert np.array_equal(r[sl], a[sl]) and np.array_equal(q[sl], k[sl])
    assert np.array_equal(r[3], a[3]) and np.array_equal(r[-1], a[-1]) and np.array_equal(np.asarray(r), a)
    assert np.array_equal(np.concatenate([r, r]), np.concatenate([a, a]))
    x = r[0:2]
    x[:] = 0  # a copy: the file is untouched
    assert np.array_equal(r[0:2], a[0:2])


def test_store_reads_cached_sets_by_rows(tmp_path):
    from carttrack.geometry.local_features import FileRows, LocalFeatureStore
    paths = _images(tmp_path)
    names = [p.name for p in paths]
    made = LocalFeatureStore(SiftExtractor(), tmp_path / "c").features(paths, names)
    again = LocalFeatureStore(SiftExtractor(), tmp_path / "c").features(paths, names)
    ref = SiftExtractor().extract(paths, names)
    for fs in (made, again):
        assert isinstance(fs.descriptors, FileRows) and isinstance(fs.keypoints_px, FileRows)
        for i in range(len(paths)):
            k, d = fs.get(i)
            kr, dr = ref.get(i)
            assert np.array_equal(k, kr) and np.array_equal(d, dr)
