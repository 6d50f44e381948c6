"""Speed work of issue 17 (second part): what `run` no longer recomputes per process.

The calibration pairs' localizations and the measurement model's fit are kept on disk,
keyed by their inputs, and read back equal to a fresh computation."""
from __future__ import annotations

import json

import numpy as np
import pytest

import carttrack.protocol as protocol
import carttrack.trackers.calibration as calibration
from carttrack.config import MeasurementConfig
from carttrack.trackers.calibration import fit_measurement_model
from simulate import calibration_pairs as sim_pairs
from simulate import make_store


@pytest.fixture
def pairs():
    return sim_pairs(make_store(), np.random.default_rng(5), n_videos=2, n_frames=200)


def test_measurement_model_fit_is_cached_on_disk_and_read_back_equal(pairs, tmp_path, monkeypatch):
    cfg = MeasurementConfig()
    calibration._CACHE.clear()
    fresh = fit_measurement_model(pairs, cfg, 500.0, tmp_path)
    assert fresh.calibrated
    (entry,) = (tmp_path / "models" / "measurement").glob("fit-*.json")
    calibration._CACHE.clear()
    monkeypatch.setattr(calibration, "_fit", lambda *a, **k: pytest.fail("refitted despite the cache entry"))
    back = fit_measurement_model(pairs, cfg, 500.0, tmp_path)
    assert back.params() == fresh.params() and back.info == json.loads(json.dumps(fresh.info))
    # other inputs: another entry (a changed config, area or pair is refitted)
    monkeypatch.undo()
    calibration._CACHE.clear()
    fit_measurement_model(pairs, MeasurementConfig(likelihood_power=0.5), 500.0, tmp_path)
    fit_measurement_model(pairs, cfg, 900.0, tmp_path)
    assert len(list((tmp_path / "models" / "measurement").glob("fit-*.json"))) == 3
    # an unreadable entry is refitted (and rewritten), not an error
    calibration._CACHE.clear()
    entry.write_text("{not json")
    again = fit_measurement_model(pairs, cfg, 500.0, tmp_path)
    assert again.params() == fresh.params() and json.loads(entry.read_text())["params"] == fresh.params()
    # no cache folder: nothing written, same fit
    calibration._CACHE.clear()
    assert fit_measurement_model(pairs, cfg, 500.0, None).params() == fresh.params()


def test_calibration_pairs_are_read_back_from_the_cache_without_a_search(tiny_dataset, tmp_path, monkeypatch):
    from carttrack.data import load_dataset
    from carttrack.features import FeatureStore
    from carttrack.localizers.retrieval import RetrievalLocalizer
    from conftest import FakeExtractor

    cache = tmp_path / "cache"
    monkeypatch.setattr(protocol, "make_localizer",
                        lambda name, cache_dir, k=10, **kw: RetrievalLocalizer(FeatureStore(FakeExtractor(), cache_dir),
                                                                               k=k, index="exact"))
    ds = load_dataset(tiny_dataset)
    refs = [ds.video(v) for v in ds.labelled_ids]
    first = protocol.calibration_pairs("cnn", refs, cache, 3)
    assert len(list((cache / "measurements").glob("cnn-*/*-nn.npz"))) == len(refs)
    monkeypatch.setattr(protocol, "search", lambda *a, **k: pytest.fail("searched despite the cache entries"))
    second = protocol.calibration_pairs("cnn", refs, cache, 3)
    assert [v.video_id for _, v in second] == [v.video_id for _, v in first]
    for (a, _), (b, _) in zip(first, second):
        assert a.names == b.names and a.source == b.source
        for f in ("t_s", "pos_m", "heading_rad", "score", "valid", "ref_index"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    # without a cache folder nothing is persisted: the search runs
    with pytest.raises(pytest.fail.Exception, match="searched"):
        protocol.calibration_pairs("cnn", refs, None, 3)


def test_file_digests_persist_across_processes_while_the_files_are_unchanged(tmp_path, monkeypatch):
    """use_digest_memo: a later process (simulated by clearing the in-process memo) takes a
    file's digest from CACHE/digests while its stat signature is the one it was hashed with;
    a changed file is read again, and a broken memo file is only ignored."""
    import os

    import carttrack.cache as cache
    monkeypatch.setattr(cache, "_FILE_DIGESTS", {})
    monkeypatch.setattr(cache, "_DIGEST_MEMOS", {})
    reads = []
    real = cache._read_input
    monkeypatch.setattr(cache, "_read_input", lambda p, what="file": reads.append(os.fspath(p)) or real(p, what))
    files = [tmp_path / f"{i}.jpg" for i in range(3)]
    for i, f in enumerate(files):
        f.write_bytes(b"image %d" % i)
    memo_dir = tmp_path / "cache"
    cache.use_digest_memo(memo_dir)
    h = cache.hash_files(files)
    assert len(reads) == 3 and not cache.digest_memo_path(memo_dir).exists()  # written once, at the flush
    cache.flush_digest_memos()
    assert cache.digest_memo_path(memo_dir).is_file()

    def new_process():
        cache.flush_digest_memos()  # what the exit of the previous process does
        cache._FILE_DIGESTS.clear()
        cache._DIGEST_MEMOS.clear()
        cache.use_digest_memo(memo_dir)

    new_process()
    assert cache.hash_files(files) == h and len(reads) == 3  # nothing read
    files[1].write_bytes(b"IMAGE 1")  # same size, new bytes: ctime / mtime change
    new_process()
    h2 = cache.hash_files(files)
    assert h2 != h and reads[3:] == [os.fspath(files[1])]
    new_process()
    assert cache.hash_files(files) == h2 and len(reads) == 4  # the re-hash was written back
    # a broken memo: ignored, every file read again, the memo rewritten
    cache.digest_memo_path(memo_dir).write_text("[1, 2")
    new_process()
    assert cache.hash_files(files) == h2 and len(reads) == 7
    # a memo registered after the files were hashed gets them at the next flush
    other = tmp_path / "other-cache"
    cache.use_digest_memo(other)
    cache.hash_files(files[:1])
    cache.flush_digest_memos()
    assert json.loads(cache.digest_memo_path(other).read_text()).keys() == {os.fspath(f) for f in files}
    # a deleted file leaves the memo at the next write
    files[2].unlink()
    cache._DIGEST_MEMOS[cache.digest_memo_path(other)] = True
    cache.flush_digest_memos()
    assert json.loads(cache.digest_memo_path(other).read_text()).keys() == {os.fspath(f) for f in files[:2]}
    files[2].write_bytes(b"image 2")
    # a released memo gets nothing more
    before = cache.digest_memo_path(other).read_text()
    cache.release_digest_memo(other)
    cache.hash_files(files)
    cache.flush_digest_memos()
    assert cache.digest_memo_path(other).read_text() == before
    # without a registered memo nothing persists
    cache._FILE_DIGESTS.clear()
    cache._DIGEST_MEMOS.clear()
    assert cache.hash_files(files) == h2 and len(reads) == 11
