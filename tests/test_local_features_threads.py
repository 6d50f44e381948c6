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
