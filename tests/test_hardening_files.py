"""Issue 12 (hardening), the file side: damaged caches (2), file-system faults (4), the
atomic writer's modes, links and non-regular targets (5), and the writer/reader round
trip (8). Every case on files the tests make."""
from __future__ import annotations

import logging
import math
import os
import stat
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

from carttrack.cache import (CorruptCacheEntry, OutputError, atomic_save_npz, atomic_write_text, check_output_dir,
                             check_output_file, clean_stale_tmp, hash_files, load_npz)
from carttrack.cli import main
from carttrack.errors import DataError
from carttrack.features import FeatureStore
from carttrack.io import read_predictions, read_trajectory, write_trajectory
from carttrack.measurement import Trajectory
from conftest import FakeExtractor, write_image


# --- 2: damaged or wrong-content cache entries ---------------------------------------------

class SizedFake(FakeExtractor):
    dim = 48  # 4x4 RGB thumbnail


@pytest.fixture
def store_and_images(tmp_path):
    paths = []
    for i in range(6):
        p = tmp_path / f"{i:06d}.jpg"
        write_image(p, i)
        paths.append(p)
    ext = SizedFake()
    return FeatureStore(ext, tmp_path / "cache"), ext, paths, [p.name for p in paths]


def _entry(store):
    (entry,) = list(store.folder().glob("*.npz"))
    return entry


def _truncate(p):
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _cut_last_byte(p):
    p.write_bytes(p.read_bytes()[:-1])


def _flip_bytes(p):
    b = bytearray(p.read_bytes())
    z = zipfile.ZipFile(p)
    info = z.getinfo("features.npy")
    mid = info.header_offset + 200 + info.compress_size // 2  # inside the stored array data
    for j in range(mid, mid + 8):
        b[j] ^= 0xFF
    p.write_bytes(bytes(b))


def _rewrite(p, plain: bool, **change):
    z = dict(np.load(p))
    z.pop("__sha256__")
    z.update({k: v(z) for k, v in change.items()})
    if plain:  # a valid npz, no checksum (e.g. written by hand or an old version)
        with open(p, "wb") as f:
            np.savez(f, **z)
    else:  # a valid, checksummed entry that still holds the wrong thing
        atomic_save_npz(p, **z)


DAMAGE = {
    "truncated": _truncate,
    "last byte cut": _cut_last_byte,
    "bytes flipped": _flip_bytes,
    "one row fewer": lambda p: _rewrite(p, True, features=lambda z: z["features"][:-1]),
    "one row fewer, checksummed": lambda p: _rewrite(p, False, features=lambda z: z["features"][:-1]),
    "other width": lambda p: _rewrite(p, False, features=lambda z: np.hstack([z["features"], z["features"]])),
    "NaN rows": lambda p: _rewrite(p, False, features=lambda z: np.where(np.arange(len(z["features"]))[:, None] == 2,
                                                                         np.nan, z["features"])),
    "other names": lambda p: _rewrite(p, False, names=lambda z: z["names"][::-1]),
    "not an npz": lambda p: p.write_bytes(b"hello"),
    "empty": lambda p: p.write_bytes(b""),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_feature_entry_is_recomputed_with_one_warning(store_and_images, damage, caplog):
    store, ext, paths, names = store_and_images
    good = store.features(paths, names)
    assert ext.calls == 1
    DAMAGE[damage](_entry(store))
    with caplog.at_level(logging.WARNING, logger="carttrack"):
        again = store.features(paths, names)
        np.testing.assert_array_equal(again, good)
        assert ext.calls == 2  # recomputed
        store.features(paths, names)  # the rewritten entry is used, silently
    assert ext.calls == 2
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "damaged cache entry" in warnings[0].getMessage()


def test_load_npz_checksum_and_errors(tmp_path):
    p = atomic_save_npz(tmp_path / "a.npz", x=np.arange(5.0), names=np.array(["a", "b"]))
    assert load_npz(p)["x"].tolist() == [0, 1, 2, 3, 4]
    z = dict(np.load(p))
    z["x"] = z["x"] + 1  # content changed, old checksum kept
    with open(p, "wb") as f:
        np.savez(f, **z)
    with pytest.raises(CorruptCacheEntry, match="checksum"):
        load_npz(p)
    _cut_last_byte(p)
    with pytest.raises(CorruptCacheEntry):  # a ValueError: every existing `except ValueError` retrains
        load_npz(p)
    assert issubclass(CorruptCacheEntry, ValueError)
    with pytest.raises(FileNotFoundError):
        load_npz(tmp_path / "none.npz")


def test_sigkill_during_a_write_leaves_nothing_that_a_later_write_does_not_clean(tmp_path):
    target = tmp_path / "f.npz"
    code = ("import os, time, carttrack.cache as c\n"
            "os.replace = lambda a, b: (print('ready', flush=True), time.sleep(60))\n"
            f"c.atomic_write_bytes({str(target)!r}, b'x' * 1000)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    p.kill()
    p.wait()
    left = [q.name for q in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith(".f.npz.") and left[0].endswith(".tmp")
    old = tmp_path / ".f.npz.abc123xy.tmp"  # an older writer's name (no pid), a day old
    old.write_bytes(b"y")
    os.utime(old, (time.time() - 86400, time.time() - 86400))
    atomic_save_npz(target, a=np.zeros(3))
    assert [q.name for q in tmp_path.iterdir()] == ["f.npz"]


def test_a_live_writers_temp_file_is_kept(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        live = tmp_path / f".f.csv.{sleeper.pid}.abcd1234.tmp"
        live.write_bytes(b"partial")
        assert clean_stale_tmp(tmp_path / "f.csv") == 0
        atomic_write_text(tmp_path / "f.csv", "x\n")
        assert live.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


# --- 4: file-system faults before the work ----------------------------------------------

def _run(tiny_dataset, tmp_path, *extra):
    return main(["run", "1", "--data", str(tiny_dataset), "--tracker", "none", "--no-progress", *extra])


@pytest.mark.parametrize("setup, out_arg, match", [
    (lambda t: (t / "d").mkdir(), "d", "is a directory"),
    (lambda t: (t / "f").write_text("x"), "f/t.csv", "f is a file, not a directory"),
    (lambda t: (t / "f").write_text("x"), "f/sub/t.csv", "f is a file, not a directory"),
])
def test_bad_out_paths_fail_before_any_work(tmp_path, tiny_dataset, capsys, setup, out_arg, match):
    setup(tmp_path)
    cache = tmp_path / "c"
    assert _run(tiny_dataset, tmp_path, "--out", str(tmp_path / out_arg), "--cache", str(cache)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0] and "Traceback" not in err[0]
    assert not cache.exists()  # nothing was computed


def test_read_only_out_folder_and_unwritable_cache(tmp_path, tiny_dataset, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr("carttrack.cache.os.access",  # root ignores permissions: fake the verdict
                        lambda p, mode: False if os.path.abspath(p) == str(ro) else real_access(p, mode))
    assert _run(tiny_dataset, tmp_path, "--out", str(ro / "t.csv"), "--cache", str(tmp_path / "c")) == 2
    assert "folder" in capsys.readouterr().err and not (tmp_path / "c").exists()
    assert _run(tiny_dataset, tmp_path, "--out", str(tmp_path / "t.csv"), "--cache", str(ro / "c")) == 2
    err = capsys.readouterr().err
    assert "cache folder" in err and "not writable" in err
    with pytest.raises(OutputError, match="not writable"):
        check_output_dir(ro / "x")


def test_cache_is_a_file(tmp_path, tiny_dataset, capsys):
    (tmp_path / "cf").write_text("x")
    assert _run(tiny_dataset, tmp_path, "--out", str(tmp_path / "t.csv"), "--cache", str(tmp_path / "cf")) == 2
    assert "cf: cannot use as cache folder: it is a file" in capsys.readouterr().err
    assert main(["evaluate", "--data", str(tiny_dataset), "--out-dir", str(tmp_path / "cf"), "--trackers", "none",
                 "--cache", str(tmp_path / "c")]) == 2
    assert "reports folder" in capsys.readouterr().err


def test_unreadable_image_is_a_one_line_error(tmp_path, tiny_dataset, monkeypatch):
    from carttrack.data import load_dataset
    bad = tiny_dataset / "images" / "1L000040.jpg"
    real_access = os.access
    monkeypatch.setattr("carttrack.data.os.access",
                        lambda p, mode: False if str(p) == str(bad) else real_access(p, mode))
    with pytest.raises(DataError) as e:
        load_dataset(tiny_dataset)
    assert "not readable" in str(e.value) and "1L000040.jpg" in str(e.value) and e.value.line is not None
    # and past the pre-flight (a file that turned unreadable): hashing names it too
    d = tmp_path / "adir.jpg"
    d.mkdir()
    with pytest.raises(DataError, match="adir.jpg: cannot read file"):
        hash_files([d])


def test_a_write_failure_after_the_work_is_one_line(tmp_path, capsys, monkeypatch):
    import carttrack.cache as cache
    src = tmp_path / "in.csv"
    src.write_text("t,x,y,theta\n" + "".join(f"{i / 3},{0.3 * i},0,0\n" for i in range(30)))

    def denied(a, b):  # the folder passed the pre-flight check, then refuses the rename
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(cache.os, "replace", denied)
    out = tmp_path / "t.csv"
    assert main(["smooth", str(src), "--out", str(out), "--tracker", "pf"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "t.csv: cannot write: Permission denied" in err[0]
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


# --- 5: modes, links, non-regular targets ------------------------------------------------

@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_new_files_respect_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        p = atomic_write_text(tmp_path / "a.txt", "x")
        q = atomic_save_npz(tmp_path / "b.npz", a=np.zeros(2))
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == mode and stat.S_IMODE(q.stat().st_mode) == mode


def test_an_existing_files_mode_is_kept(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("old")
    os.chmod(p, 0o640)
    atomic_write_text(p, "new")
    assert p.read_text() == "new" and stat.S_IMODE(p.stat().st_mode) == 0o640


def test_writes_go_through_symlinks(tmp_path):
    real = tmp_path / "sub" / "real.csv"
    real.parent.mkdir()
    real.write_text("old")
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    atomic_write_text(link, "new")
    assert link.is_symlink() and real.read_text() == "new"
    dangling = tmp_path / "dangling.csv"
    dangling.symlink_to(tmp_path / "target.csv")
    atomic_write_text(dangling, "made")
    assert dangling.is_symlink() and (tmp_path / "target.csv").read_text() == "made"


def test_non_regular_targets_are_refused(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="FIFO"):
        atomic_write_text(fifo, "x")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    with pytest.raises(OutputError, match="character device"):
        check_output_file("/dev/null")
    link = tmp_path / "l"
    link.symlink_to(fifo)
    with pytest.raises(OutputError, match="FIFO"):
        atomic_write_text(link, "x")
    with pytest.raises(OutputError, match="directory"):
        atomic_write_text(tmp_path, "x")


# --- 8: every file carttrack writes reads back ---------------------------------------------

def _traj(t, cov=None, pos=None):
    n = len(t)
    pos = np.column_stack([np.linspace(-3, 3, n), np.linspace(1, 2, n)]) if pos is None else pos
    return Trajectory(tuple(f"f{i}" for i in range(n)), np.asarray(t, float), pos,
                      np.linspace(-math.pi, math.pi - 0.1, n), cov, "test")


@pytest.mark.parametrize("t", [
    [1.0, 1.001, 1.002],                        # 1 ms apart
    [0.5, 0.50001, 0.500011],                   # 10 us, then 1 us apart
    [1.7e9, 1.7e9 + 0.001, 1.7e9 + 0.002],      # unix times, 1 ms apart
    [-5.0, 0.0, 1.0 / 3.0],
])
def test_times_read_back_exactly(tmp_path, t):
    r = read_trajectory(write_trajectory(tmp_path / "t.csv", _traj(t)))
    assert r.t_s.tolist() == list(t)


def test_covariances_read_back(tmp_path):
    good = np.diag([0.04, 0.09, 0.01])
    good[0, 1] = good[1, 0] = 0.01
    cov = np.stack([good, np.zeros((3, 3)), np.full((3, 3), np.nan),
                    np.array([[1.0, 1.0, 0], [1.0, 1.0, 0], [0, 0, -1e-12]]),  # singular and slightly negative
                    np.diag([1e-20, 1e6, 1e-30])])
    p = write_trajectory(tmp_path / "t.csv", _traj(np.arange(5.0), cov))
    r = read_trajectory(p)
    np.testing.assert_array_equal(r.cov[0][:2, :2], good[:2, :2])  # exact
    assert r.cov[0][2, 2] == pytest.approx(good[2, 2], rel=1e-12)  # written as its square root
    assert np.isnan(r.cov[2]).all()  # written as unknown, read as unknown
    for i in (1, 3, 4):
        c = r.cov[i]
        assert c[0, 0] > 0 and c[0, 0] * c[1, 1] - c[0, 1] ** 2 > 0 and c[2, 2] > 0
    np.testing.assert_allclose(r.cov[3][:2, :2], cov[3][:2, :2], atol=1e-8)
    # a prediction file needs a covariance on every row (or none): one clear error
    with pytest.raises(DataError, match="column 'cov_xx' is empty") as e:
        read_predictions(p)
    assert e.value.line == 4
    # and without the unknown row, the file feeds a tracker
    ok = _traj(np.arange(4.0), np.delete(cov, 2, axis=0))
    m = read_predictions(write_trajectory(tmp_path / "ok.csv", ok))
    assert np.isfinite(m.cov).all()


def test_huge_covariance_is_unknown_and_a_diverged_position_is_not_written(tmp_path):
    from carttrack.errors import CarttrackError
    cov = np.stack([np.diag([1e16, 1e16, 1e4]), np.diag([1e31, 1.0, 1.0])])  # a PF after a huge gap; beyond
    r = read_trajectory(write_trajectory(tmp_path / "t.csv", _traj([0.0, 1.0], cov)))
    assert r.cov[0][0, 0] == 1e16 and np.isnan(r.cov[1]).all()
    with pytest.raises(CarttrackError, match="beyond"):
        write_trajectory(tmp_path / "far.csv", _traj([0.0, 1.0], pos=np.array([[0.0, 0.0], [2e6, 0.0]])))
    assert not (tmp_path / "far.csv").exists()


def test_smooth_output_reads_back_for_every_tracker(tmp_path):
    src = tmp_path / "in.csv"
    src.write_text("t,x,y,theta\n" + "".join(f"{i * 1e-4 + 100:.4f},{0.001 * i:.4f},0,0\n" for i in range(40)))
    for tracker in ("none", "pf", "ukf", "smoother", "fixedlag"):
        out = tmp_path / f"{tracker}.csv"
        assert main(["smooth", str(src), "--out", str(out), "--tracker", tracker]) == 0
        r = read_trajectory(out)
        assert len(r) == 40
        assert main(["smooth", str(out), "--out", str(tmp_path / "again.csv"), "--tracker", "none"]) == 0


def test_a_failed_cache_write_only_warns(store_and_images, monkeypatch, caplog):
    import carttrack.cache as cache
    store, ext, paths, names = store_and_images

    def full(a, b):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(cache.os, "replace", full)
    with caplog.at_level(logging.WARNING, logger="carttrack"):
        f = store.features(paths, names)
    assert f.shape == (6, 48) and "no space left" in caplog.text
