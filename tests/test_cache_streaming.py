"""A cache entry's checksum checked by streaming its file (check_npz_streaming): the
verdicts of load_npz, without loading the arrays; the local-feature store reads its
cached sets that way."""
import io
import zipfile

import numpy as np
import pytest

import carttrack.cache as cache_mod
from carttrack.cache import CHECKSUM_KEY, CorruptCacheEntry, arrays_sha256, atomic_save_npz, check_npz_streaming, load_npz


def _entry(tmp_path, name="e.npz"):
    rng = np.random.default_rng(3)
    arrays = {"names": np.array(["a", "b", "c"]), "offsets": np.array([0, 4, 9, 12], np.int64),
              "keypoints_px": rng.random((12, 2), dtype=np.float32),
              "descriptors": rng.integers(0, 256, (12, 128)).astype(np.uint8)}
    return atomic_save_npz(tmp_path / name, **arrays), arrays


def _data_offset(path, key):
    return cache_mod.npz_member_layout(path, key)[0]


def test_a_sound_entry_passes_and_returns_only_what_was_asked(tmp_path, monkeypatch):
    path, arrays = _entry(tmp_path)
    for chunk in (7, 1 << 20):  # many reads per member, or one
        monkeypatch.setattr(cache_mod, "STREAM_CHUNK_BYTES", chunk)
        got = check_npz_streaming(path, load=("names", "offsets"))
        assert set(got) == {"names", "offsets"}
        assert np.array_equal(got["names"], arrays["names"]) and np.array_equal(got["offsets"], arrays["offsets"])
    assert check_npz_streaming(path) == {}


@pytest.mark.parametrize("member", ["descriptors", "keypoints_px", "offsets"])
def test_a_flipped_byte_in_any_member_fails_as_load_npz_does(tmp_path, member):
    path, _ = _entry(tmp_path)
    raw = bytearray(path.read_bytes())
    raw[_data_offset(path, member) + 5] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(CorruptCacheEntry):
        load_npz(path)
    with pytest.raises(CorruptCacheEntry, match="checksum"):
        check_npz_streaming(path)


def test_truncated_missing_checksum_and_not_a_zip_are_corrupt(tmp_path):
    path, arrays = _entry(tmp_path)
    raw = path.read_bytes()
    (tmp_path / "short.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # no checksum
    (tmp_path / "plain.npz").write_bytes(buf.getvalue())
    for name in ("short.npz", "junk.npz", "plain.npz"):
        with pytest.raises(CorruptCacheEntry):
            check_npz_streaming(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        check_npz_streaming(tmp_path / "absent.npz")


def test_a_compressed_entry_is_checked_by_loading_it(tmp_path):
    _, arrays = _entry(tmp_path)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays, **{CHECKSUM_KEY: np.array(arrays_sha256(arrays))})
    path = tmp_path / "z.npz"
    path.write_bytes(buf.getvalue())
    with zipfile.ZipFile(path) as zf:
        assert zf.getinfo("descriptors.npy").compress_type == zipfile.ZIP_DEFLATED
    got = check_npz_streaming(path, load=("offsets",))
    assert np.array_equal(got["offsets"], arrays["offsets"])


def test_local_feature_store_reads_its_entries_without_loading_them(tmp_path, monkeypatch):
    import cv2

    import carttrack.geometry.local_features as lf
    from carttrack.geometry.local_features import FileRows, LocalFeatureStore, SiftExtractor
    rng = np.random.default_rng(5)
    paths = []
    for i in range(4):
        img = cv2.GaussianBlur(rng.integers(0, 256, (144, 256)).astype(np.uint8), (5, 5), 1.5)
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    names = [p.name for p in paths]
    made = LocalFeatureStore(SiftExtractor(), tmp_path / "c").features(paths, names)
    entry = next((tmp_path / "c" / "local_features").rglob("*.npz"))

    def no_load(*a, **k):
        raise AssertionError("the entry was loaded whole")
    monkeypatch.setattr(lf, "load_npz", no_load)
    again = LocalFeatureStore(SiftExtractor(), tmp_path / "c").features(paths, names)
    assert isinstance(again.descriptors, FileRows) and isinstance(again.keypoints_px, FileRows)
    for i in range(len(paths)):
        assert all(np.array_equal(x, y) for x, y in zip(made.get(i), again.get(i)))
    monkeypatch.undo()
    # a damaged entry is not read back: recomputed, rewritten, the same features
    raw = bytearray(entry.read_bytes())
    raw[_data_offset(entry, "descriptors") + 100] ^= 0x40
    entry.write_bytes(bytes(raw))
    fixed = LocalFeatureStore(SiftExtractor(), tmp_path / "c").features(paths, names)
    fresh = SiftExtractor().extract(paths, names)  # (made reads the old, damaged file it holds open)
    for i in range(len(paths)):
        assert all(np.array_equal(x, y) for x, y in zip(fresh.get(i), fixed.get(i)))
    check_npz_streaming(entry)  # sound again
