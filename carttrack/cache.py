"""On-disk cache and atomic writes: the one safe writer every output and cache file uses.

Every artifact is written to a temporary file in the destination folder and moved
into place with ``os.replace``, so a crash never leaves a half-written file. The
writer

* writes *through* a symlink (the link stays, its target gets the new content);
* refuses a target that is not a regular file (a directory, FIFO, device, socket);
* gives a new file the mode ``0666 & ~umask`` (like ``open``) and keeps the mode of a
  file it replaces (``mkstemp`` alone would make every file 0600);
* removes the temporary files of earlier writers of the same target that were killed
  (SIGKILL) before they could clean up;
* turns a file-system failure into one :class:`OutputError` naming the path.

Cache entries written by :func:`atomic_save_npz` carry a sha256 of their arrays;
:func:`load_npz` checks it and turns every kind of damage (truncation, flipped bytes,
a bad CRC, a missing or wrong checksum) into :class:`CorruptCacheEntry`, a
``ValueError``, so callers recompute instead of crashing.
"""
from __future__ import annotations

import atexit
import errno
import hashlib
import io
import json
import logging
import os
import re
import stat
import tempfile
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np
from platformdirs import user_cache_dir

from .errors import CarttrackError, DataError

log = logging.getLogger(__name__)

CACHE_ENV = "CARTTRACK_CACHE"
CHECKSUM_KEY = "__sha256__"
STALE_TMP_S = 3600.0   # a temporary file of a writer whose process is unknown counts as stale after this long


class OutputError(CarttrackError, OSError):
    """An output or cache path that cannot be written (names the path and why); an
    ``OSError`` too, for callers that catch those."""


class CorruptCacheEntry(ValueError):
    """A cache entry that is damaged or does not hold what its name promises."""


def default_cache_dir() -> Path:
    """``$CARTTRACK_CACHE`` if set, else the user's cache directory for carttrack."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path(user_cache_dir("carttrack"))


# --- paths: checks before the work starts ---------------------------------------------

def _kind(st_mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(st_mode):
            return name
    return "not a regular file"


def _existing_ancestor(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_dir_creatable(folder: Path, what: str, target: Path) -> None:
    """``folder`` exists as a writable directory or can be created as one."""
    anc = _existing_ancestor(folder)
    if not anc.is_dir():
        raise OutputError(f"{target}: cannot write {what}: {anc} is a file, not a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{target}: cannot write {what}: folder {anc} is not writable")


def resolve_target(path: str | Path) -> Path:
    """The file a write to ``path`` lands in: symlinks followed (also dangling ones)."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def check_output_file(path: str | Path, what: str = "output") -> Path:
    """Raise :class:`OutputError` unless a file can be (re)written at ``path``; returns the
    resolved target. Cheap: call it before the work that produces the file."""
    path = Path(path)
    target = resolve_target(path)
    try:
        st = os.stat(target)
    except (FileNotFoundError, NotADirectoryError):
        st = None  # the folder checks below say why
    except OSError as e:
        raise OutputError(f"{path}: cannot write {what}: {e.strerror}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise OutputError(f"{path}: cannot write {what}: it is {_kind(st.st_mode)}, not a regular file")
    _check_dir_creatable(target.parent, what, path)
    return target


def check_output_dir(path: str | Path, what: str = "folder") -> Path:
    """Raise :class:`OutputError` unless ``path`` is (or can be made) a writable directory."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: cannot use as {what}: it is a file, not a directory")
    _check_dir_creatable(path, what, path)
    return path


def ensure_dir(path: str | Path, what: str = "folder") -> Path:
    """``mkdir -p`` with a one-line :class:`OutputError` instead of a traceback."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"{path}: cannot create {what}: a file of that name is in the way") from None
    except OSError as e:
        raise OutputError(f"{path}: cannot create {what}: {e.strerror or e}") from None
    return path


# --- the atomic writer -------------------------------------------------------------------

def _umask() -> int:
    try:  # Linux >= 4.7: read it without changing it (os.umask is process-global)
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


_TMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[^.]+\.tmp$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def clean_stale_tmp(target: Path) -> int:
    """Remove temporary files that killed writers of ``target`` left behind: those of a
    process that no longer exists, and any (older format, unknown writer) older than
    ``STALE_TMP_S``. Returns how many were removed."""
    removed = 0
    prefix = f".{target.name}."
    try:
        entries = [e for e in os.scandir(target.parent) if e.name.startswith(prefix) and e.name.endswith(".tmp")]
    except OSError:
        return 0
    now = time.time()
    for e in entries:
        m = _TMP_RE.match(e.name)
        try:
            if m and m.group("name") == target.name:
                stale = int(m.group("pid")) != os.getpid() and not _pid_alive(int(m.group("pid")))
            else:
                stale = now - e.stat(follow_symlinks=False).st_mtime > STALE_TMP_S
            if stale and e.is_file(follow_symlinks=False):
                os.unlink(e.path)
                removed += 1
        except OSError:
            continue
    if removed:
        log.info("removed %d stale temporary file(s) of %s", removed, target)
    return removed


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see the module doc). Returns ``path``."""
    path = Path(path)
    target = check_output_file(path)
    try:
        old_mode = stat.S_IMODE(os.stat(target).st_mode)
    except (FileNotFoundError, NotADirectoryError):
        old_mode = None
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror or e}") from None
    ensure_dir(target.parent)
    clean_stale_tmp(target)
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp")
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror or e}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fchmod(f.fileno(), old_mode if old_mode is not None else 0o666 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):
            why = "no space left on the device" if e.errno == errno.ENOSPC else (e.strerror or str(e))
            raise OutputError(f"{path}: cannot write: {why}") from None
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


# --- npz cache entries with a checksum -------------------------------------------------

def arrays_sha256(arrays: dict) -> str:
    """sha256 over the names, dtypes, shapes and bytes of arrays (sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(a for a in arrays if a != CHECKSUM_KEY):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def atomic_save_npz(path: str | Path, **arrays) -> Path:
    """Save arrays as a checksummed ``.npz`` atomically."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    buf = io.BytesIO()
    np.savez(buf, **arrays, **{CHECKSUM_KEY: np.array(arrays_sha256(arrays))})
    return atomic_write_bytes(path, buf.getvalue())


def load_npz(path: str | Path, require_checksum: bool = False) -> dict[str, np.ndarray]:
    """Arrays of a ``.npz`` written by :func:`atomic_save_npz`, checksum verified.

    Raises :class:`CorruptCacheEntry` (a ``ValueError``) when the file is truncated,
    has flipped bytes or a bad CRC, holds pickled objects, or fails its checksum;
    ``FileNotFoundError`` when it is absent. Entries written before checksums existed
    have none: accepted unless ``require_checksum`` (callers check their content)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error, RuntimeError) as e:
        raise CorruptCacheEntry(f"{path}: damaged cache entry ({type(e).__name__}: {e})") from None
    digest = out.pop(CHECKSUM_KEY, None)
    if digest is None:
        if require_checksum:
            raise CorruptCacheEntry(f"{path}: cache entry has no checksum")
    elif str(digest) != arrays_sha256(out):
        raise CorruptCacheEntry(f"{path}: cache entry fails its checksum")
    return out


def npz_member_layout(path: str | Path, key: str, zf: zipfile.ZipFile | None = None) -> tuple[int, tuple, np.dtype]:
    """Where array ``key`` of an uncompressed ``.npz`` (what ``np.savez`` writes) lies
    in the file: ``(offset of its data, shape, dtype)``. ``ValueError`` when the member
    is compressed, not a plain C-ordered array or its headers are damaged; ``KeyError``
    when it is absent."""
    own = zf is None
    zf = zipfile.ZipFile(path) if own else zf
    try:
        info = zf.getinfo(f"{key}.npy")
    finally:
        if own:
            zf.close()
    if info.compress_type != zipfile.ZIP_STORED:
        raise ValueError(f"member {key} is compressed")
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)
        if local[:4] != b"PK\x03\x04":
            raise ValueError("bad local file header")
        name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
        f.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(f)
        if fortran or dtype.hasobject:
            raise ValueError(f"member {key} is not a plain C-ordered array")
        offset = f.tell()
    if offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize > info.header_offset + 30 + name_len + \
            extra_len + info.file_size:
        raise ValueError(f"member {key} is shorter than its header says")
    return offset, tuple(int(x) for x in shape), dtype


STREAM_CHUNK_BYTES = 8 << 20  # what check_npz_streaming reads at a time


def check_npz_streaming(path: str | Path, load: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The checksum of a cache entry written by :func:`atomic_save_npz`, checked by
    streaming its members' bytes from the file (``os.pread``, ``STREAM_CHUNK_BYTES`` at a
    time): the same verdict as :func:`load_npz` without holding the arrays, so a large
    entry that is then read row by row never sits in memory whole. Returns the members
    named in ``load`` (small ones: names, offsets) as arrays. Raises
    :class:`CorruptCacheEntry` for every kind of damage (and for an entry without a
    checksum: its content could not be trusted without loading it); an entry with a
    compressed member is checked by :func:`load_npz` instead."""
    try:
        with zipfile.ZipFile(path) as zf:
            keys = sorted(n[:-4] for n in zf.namelist() if n.endswith(".npy"))
            if CHECKSUM_KEY not in keys:
                raise CorruptCacheEntry(f"{path}: cache entry has no checksum")
            if any(zf.getinfo(f"{k}.npy").compress_type != zipfile.ZIP_STORED for k in keys):
                out = load_npz(path, require_checksum=True)
                return {k: out[k] for k in load}
            with zf.open(f"{CHECKSUM_KEY}.npy") as f:
                digest = str(np.lib.format.read_array(f, allow_pickle=False))
            layout = {k: npz_member_layout(path, k, zf) for k in keys if k != CHECKSUM_KEY}
            loaded = {}
            for k in load:
                with zf.open(f"{k}.npy") as f:
                    loaded[k] = np.lib.format.read_array(f, allow_pickle=False)
    except FileNotFoundError:
        raise
    except CorruptCacheEntry:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error, RuntimeError) as e:
        raise CorruptCacheEntry(f"{path}: damaged cache entry ({type(e).__name__}: {e})") from None
    h = hashlib.sha256()
    fd = os.open(path, os.O_RDONLY)
    try:
        for k in sorted(layout):
            offset, shape, dtype = layout[k]
            h.update(f"{k}\0{dtype.str}\0{shape}\0".encode())
            left = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            pos = offset
            while left > 0:
                buf = os.pread(fd, min(left, STREAM_CHUNK_BYTES), pos)
                if not buf:
                    raise CorruptCacheEntry(f"{path}: damaged cache entry (member {k} is truncated)")
                h.update(buf)
                pos += len(buf)
                left -= len(buf)
    finally:
        os.close(fd)
    if h.hexdigest() != digest:
        raise CorruptCacheEntry(f"{path}: cache entry fails its checksum")
    return loaded


_warned: set[str] = set()


def warn_once(key: str, message: str, *args) -> None:
    """``log.warning`` once per ``key`` per process (a damaged entry read by every fold)."""
    if key not in _warned:
        _warned.add(key)
        log.warning(message, *args)


_CODE_DIGESTS: dict[tuple[str, ...], str] = {}


def code_digest(*files) -> str:
    """Short sha1 of source files (their paths below the package and their bytes, in the
    order given), memoised per process: the part of a cache key that makes changed code
    never read an older result back."""
    key = tuple(str(Path(f).resolve()) for f in files)
    got = _CODE_DIGESTS.get(key)
    if got is None:
        root = Path(__file__).resolve().parent
        h = hashlib.sha1()
        for f in key:
            h.update(str(Path(f).relative_to(root)).encode())
            h.update(Path(f).read_bytes())
        got = _CODE_DIGESTS[key] = h.hexdigest()[:16]
    return got


def stable_hash(obj) -> str:
    """Short sha256 of a JSON-serialisable object (sorted keys)."""
    s = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(s.encode()).hexdigest()[:16]


def _read_input(path, what: str = "file") -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise DataError(path, f"{what} is missing") from None
    except OSError as e:
        raise DataError(path, f"cannot read {what}: {e.strerror or e}") from None


_FILE_DIGESTS: dict[str, tuple[tuple, bytes]] = {}  # path -> (its stat signature, sha256 of its bytes)
_DIGEST_MEMOS: dict[Path, bool] = {}  # persistent memo files in use -> whether file_digest hashed a file since
DIGEST_MEMO_VERSION = 1
_FLUSH_AT_EXIT = False  # flush_digest_memos is registered with atexit (once)


def digest_memo_path(cache_dir) -> Path:
    return Path(cache_dir) / "digests" / f"files-v{DIGEST_MEMO_VERSION}.json"


def use_digest_memo(cache_dir) -> None:
    """Keep :func:`file_digest`'s memo also in ``cache_dir`` (one JSON file), so later
    processes skip re-reading unchanged files: each entry is used only while the file's
    stat signature (size, mtime_ns, ctime_ns, inode, device) is the one it was hashed
    with, exactly as within one process. Read once per process; written (merged,
    atomically, without the entries of files that no longer exist) by
    :func:`flush_digest_memos`, which runs at the process's exit and may be called
    earlier: once per process rather than after every :func:`hash_files` (each write
    re-reads and rewrites the whole memo, megabytes for a store). An unreadable memo is
    ignored (the files are hashed again); a process that dies without exiting loses only
    its new digests."""
    global _FLUSH_AT_EXIT
    if cache_dir is None:
        return
    path = digest_memo_path(cache_dir)
    if path in _DIGEST_MEMOS:
        return
    known = _merge_digest_memo(path)
    _DIGEST_MEMOS[path] = len(_FILE_DIGESTS) > known  # this process knows more: written at the flush
    if not _FLUSH_AT_EXIT:
        atexit.register(flush_digest_memos)
        _FLUSH_AT_EXIT = True


def _merge_digest_memo(path: Path) -> int:
    """Add the memo file's entries that this process lacks; returns how many it holds."""
    try:
        entries = json.loads(path.read_text())
    except FileNotFoundError:
        return 0
    except (OSError, ValueError) as e:
        log.warning("unreadable file-digest memo %s (%s): ignored", path, e)
        return 0
    try:
        for key, (size, mtime, ctime, ino, dev, digest) in entries.items():
            if key not in _FILE_DIGESTS:
                _FILE_DIGESTS[key] = ((size, mtime, ctime, ino, dev), bytes.fromhex(digest))
    except (TypeError, ValueError, AttributeError) as e:
        log.warning("malformed file-digest memo %s (%s): ignored", path, e)
        return 0
    return len(entries)


def release_digest_memo(cache_dir) -> None:
    """Stop keeping this process's digests in ``cache_dir``'s memo (its new digests are
    not written there, now or at exit); :func:`use_digest_memo` takes it up again."""
    if cache_dir is not None:
        _DIGEST_MEMOS.pop(digest_memo_path(cache_dir), None)


def flush_digest_memos() -> None:
    """Write every memo of :func:`use_digest_memo` that this process has new digests for
    (merged with what other processes added meanwhile; entries of files that no longer
    exist are dropped, so the memo does not grow with deleted files)."""
    for path, dirty in list(_DIGEST_MEMOS.items()):
        if not dirty:
            continue
        _merge_digest_memo(path)  # keep what other processes added meanwhile
        try:
            atomic_write_text(path, json.dumps({k: [*sig, d.hex()] for k, (sig, d) in _FILE_DIGESTS.items()
                                                if os.path.exists(k)}))
        except OSError as e:
            log.warning("cannot write the file-digest memo %s (%s)", path, e)
        _DIGEST_MEMOS[path] = False


def file_digest(path) -> bytes:
    """sha256 of a file's bytes, memoised in this process per path while the file's
    size, mtime_ns, ctime_ns, inode and device stay the same (a rewrite, a replace or a
    touch changes one of them: the file is hashed again)."""
    key = os.fspath(path)
    try:
        st = os.stat(key)
    except FileNotFoundError:
        raise DataError(path, "file is missing") from None
    except OSError as e:
        raise DataError(path, f"cannot read file: {e.strerror or e}") from None
    sig = (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev)
    hit = _FILE_DIGESTS.get(key)
    if hit is not None and hit[0] == sig:
        return hit[1]
    digest = hashlib.sha256(_read_input(path)).digest()
    _FILE_DIGESTS[key] = (sig, digest)
    for memo in _DIGEST_MEMOS:
        _DIGEST_MEMOS[memo] = True
    return digest


def hash_files(paths, names=None) -> str:
    """sha256 over the names and contents of files, in the given order (each file's
    digest memoised by :func:`file_digest`)."""
    h = hashlib.sha256()
    for i, p in enumerate(paths):
        h.update((names[i] if names is not None else Path(p).name).encode())
        h.update(b"\0")
        h.update(file_digest(p))
    return h.hexdigest()[:16]


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(_read_input(path)).hexdigest()
