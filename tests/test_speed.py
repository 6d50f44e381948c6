"""Speed work of issue 17: memoised file digests, exact re-scoring of the compact index."""
from __future__ import annotations

import os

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
