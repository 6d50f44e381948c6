"""Local features (keypoints + descriptors) per image, cached per image set.

One local-feature cache per image serves every geometric consumer: the verification of
retrieval candidates (:mod:`carttrack.geometry.verification`) and, later, the visual
odometry between consecutive frames.

The default detector is OpenCV SIFT capped at ``max_keypoints`` per image (the
strongest by response), its descriptors stored as uint8 (OpenCV's SIFT descriptor
entries are integers in 0..255 held in float32, so the cast loses nothing), with
RootSIFT (L1-normalise, square root) applied at matching time when configured.

Cache layout, like the global features of :mod:`carttrack.features`:
``CACHE/local_features/<detector>-<params hash>/<images hash>.npz`` holding ``names``,
``offsets`` (M + 1,), ``keypoints_px`` (P, 2) float32 and ``descriptors`` (P, 128)
uint8; content-keyed by every image's name and bytes, written atomically, reused.
"""
from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..config import LocalFeatureSection
from ..cache import atomic_save_npz, check_npz_streaming, load_npz, stable_hash, use_digest_memo
from ..errors import DataError
from ..features import IMAGE_SIZE_WH, images_key, npz_member_memmap

log = logging.getLogger(__name__)

DESCRIPTOR_DIM = 128
EXTRACT_THREADS = 2  # threads of SiftExtractor.extract (images side by side; same output as one)


@dataclass(frozen=True)
class LocalFeatureSet:
    """The local features of a list of images, packed: image i owns rows
    ``offsets[i]:offsets[i+1]`` of ``keypoints_px`` and ``descriptors``."""

    names: tuple[str, ...]
    offsets: np.ndarray        # (M + 1,) int64
    keypoints_px: np.ndarray   # (P, 2) float32, pixel coordinates at the config's size_wh
    descriptors: np.ndarray    # (P, 128) uint8

    def __len__(self) -> int:
        return len(self.names)

    def get(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.keypoints_px[a:b], self.descriptors[a:b]

    @property
    def nbytes(self) -> int:
        return int(self.offsets.nbytes + self.keypoints_px.nbytes + self.descriptors.nbytes)

    @classmethod
    def concatenate(cls, sets: Sequence["LocalFeatureSet"]) -> "LocalFeatureSets":
        """Several sets as one, without copying their arrays."""
        return LocalFeatureSets(tuple(sets))


@dataclass(frozen=True)
class LocalFeatureSets:
    """Image sets in order, read as one (``names``, ``get(i)``, ``len``): the reference
    images of a retrieval index built from the same list of videos, without a copy."""

    sets: tuple[LocalFeatureSet, ...]

    def __post_init__(self):
        object.__setattr__(self, "_starts", np.cumsum([0] + [len(s) for s in self.sets]))
        object.__setattr__(self, "names", tuple(n for s in self.sets for n in s.names))

    def __len__(self) -> int:
        return int(self._starts[-1])

    def get(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        j = int(np.searchsorted(self._starts, i, side="right")) - 1
        if not 0 <= j < len(self.sets):
            raise IndexError(i)
        return self.sets[j].get(i - int(self._starts[j]))

    @property
    def nbytes(self) -> int:
        return sum(s.nbytes for s in self.sets)


class FileRows:
    """A read-only 2-D array kept in its file (an uncompressed ``.npz`` member), read
    with ``os.pread`` on demand: ``rows[a:b]`` (and ``rows[i]``) return fresh in-memory
    copies, so a process holds only the rows in use. Unlike a memory map, the pages read
    stay page cache (shared, reclaimable) and never count in this process's resident
    memory. ``np.asarray(rows)`` reads the whole array."""

    def __init__(self, path: Path, offset: int, shape: tuple[int, int], dtype):
        self.path = Path(path)
        self.offset = int(offset)
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.ndim = len(self.shape)
        self._row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self._fd = os.open(self.path, os.O_RDONLY)

    def __del__(self):
        fd = getattr(self, "_fd", None)
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def nbytes(self) -> int:
        return 0  # nothing held in process memory

    def _read(self, a: int, b: int) -> np.ndarray:
        n = max(0, b - a)
        want = n * self._row_bytes
        buf = os.pread(self._fd, want, self.offset + a * self._row_bytes) if want else b""
        if len(buf) != want:
            raise OSError(f"{self.path}: short read ({len(buf)} of {want} bytes)")
        return np.frombuffer(bytearray(buf), self.dtype).reshape((n,) + self.shape[1:])

    def __getitem__(self, key):
        if isinstance(key, slice):
            a, b, step = key.indices(self.shape[0])
            if step == 1:
                return self._read(a, b)
            return self._read(0, self.shape[0])[key]
        if isinstance(key, (int, np.integer)):
            i = int(key) + (self.shape[0] if key < 0 else 0)
            if not 0 <= i < self.shape[0]:
                raise IndexError(key)
            return self._read(i, i + 1)[0]
        return self._read(0, self.shape[0])[key]

    def __array__(self, dtype=None, copy=None):
        a = self._read(0, self.shape[0])
        return a if dtype is None else a.astype(dtype)


def npz_member_rows(path: Path, key: str) -> FileRows:
    """:class:`FileRows` of array ``key`` of an uncompressed ``.npz`` (see :func:`npz_member_memmap`)."""
    m = npz_member_memmap(path, key)
    try:
        return FileRows(path, m.offset, m.shape, m.dtype)
    finally:
        del m


class SiftExtractor:
    """OpenCV SIFT on grey images, capped at the strongest ``max_keypoints``."""

    name = "sift"

    def __init__(self, cfg: LocalFeatureSection = LocalFeatureSection(), size_wh=IMAGE_SIZE_WH):
        self.cfg = cfg
        self.size_wh = (int(size_wh[0]), int(size_wh[1]))
        self._sift = cv2.SIFT_create(nfeatures=cfg.max_keypoints, contrastThreshold=cfg.contrast_threshold)

    @property
    def params(self) -> dict:
        return {"detector": "sift", **asdict(self.cfg), "size_wh": list(self.size_wh), "v": 1}

    def detect(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (n, 2) float32 and uint8 descriptors (n, 128) of a uint8 grey image."""
        kps, desc = self._sift.detectAndCompute(grey, None)
        if desc is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, DESCRIPTOR_DIM), np.uint8)
        if len(kps) > self.cfg.max_keypoints:  # nfeatures may keep ties beyond the cap
            order = np.argsort([-k.response for k in kps], kind="stable")[:self.cfg.max_keypoints]
            kps = [kps[i] for i in order]
            desc = desc[order]
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        return pts, np.clip(np.rint(desc), 0, 255).astype(np.uint8)

    def read_grey(self, path: Path, name: str | None = None) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DataError(path, "image is missing or does not decode", frame=name or Path(path).name)
        if (img.shape[1], img.shape[0]) != self.size_wh:
            img = cv2.resize(img, self.size_wh, interpolation=cv2.INTER_AREA)
        return img

    def extract(self, image_paths: Sequence[Path], names: Sequence[str], progress: bool = False,
                threads: int | None = None) -> LocalFeatureSet:
        """The features of every image, in order. ``threads`` (default
        :data:`EXTRACT_THREADS`, at most the CPUs) decode and detect images side by side
        (OpenCV releases the GIL), each thread with its own detector: the same features
        as one thread, image by image (test)."""
        import os
        import threading
        from concurrent.futures import ThreadPoolExecutor

        from tqdm.auto import tqdm
        n_threads = max(1, min(int(threads or EXTRACT_THREADS), os.cpu_count() or 1))
        local = threading.local()

        def one(item):
            ex = getattr(local, "ex", None)
            if ex is None:
                ex = local.ex = self if threading.current_thread() is threading.main_thread() else \
                    SiftExtractor(self.cfg, self.size_wh)
            return ex.detect(ex.read_grey(*item))

        items = list(zip(image_paths, names))
        pts, descs, offs = [], [], [0]
        with ThreadPoolExecutor(n_threads) as pool, tqdm(total=len(items), desc="local features", unit="img",
                                                         disable=not progress, leave=False) as bar:
            results = map(one, items) if n_threads == 1 else pool.map(one, items)  # in order
            for k, d in results:
                pts.append(k)
                descs.append(d)
                offs.append(offs[-1] + len(k))
                bar.update(1)
        return LocalFeatureSet(tuple(names), np.asarray(offs, np.int64),
                               np.concatenate(pts) if pts else np.zeros((0, 2), np.float32),
                               np.concatenate(descs) if descs else np.zeros((0, DESCRIPTOR_DIM), np.uint8))


class LocalFeatureStore:
    """Local features computed once per (detector params, image set), cached on disk
    (``cache_dir`` None: computed, never stored) and memoised in memory per set."""

    def __init__(self, extractor: SiftExtractor | None = None, cache_dir: Path | None = None, progress: bool = False):
        self.extractor = extractor or SiftExtractor()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.progress = progress
        self._memo: dict[str, LocalFeatureSet] = {}
        use_digest_memo(self.cache_dir)  # the images' digests, kept across processes (keys of the entries)

    def folder(self) -> Path:
        return self.cache_dir / "local_features" / f"{self.extractor.name}-{stable_hash(self.extractor.params)}"

    def key(self, image_paths: Sequence[Path], names: Sequence[str]) -> str:
        return images_key(image_paths, names)

    def features(self, image_paths: Sequence[Path], names: Sequence[str]) -> LocalFeatureSet:
        names = list(names)
        key = self.key(image_paths, names)
        if key in self._memo:
            return self._memo[key]
        path = self.folder() / f"{key}.npz" if self.cache_dir is not None else None
        out = None
        if path is not None and path.is_file():
            out = self._read_entry(path, names)
            if out is not None:
                self._memo[key] = out
                return out
            try:
                z = load_npz(path)
                if list(z["names"]) == names:
                    out = LocalFeatureSet(tuple(names), z["offsets"], z["keypoints_px"], z["descriptors"])
                    log.info("local features from cache %s", path)
            except (OSError, ValueError, KeyError):
                log.warning("unreadable cache entry %s: recomputing", path)
        if out is None:
            out = self.extractor.extract(list(image_paths), names, progress=self.progress)
            if path is not None:
                atomic_save_npz(path, names=np.array(names), offsets=out.offsets, keypoints_px=out.keypoints_px,
                                descriptors=out.descriptors)
                log.info("local features written to %s", path)
        if path is not None:
            out = self._mapped(path, out)
        self._memo[key] = out
        return out

    @staticmethod
    def _read_entry(path: Path, names: list[str]) -> LocalFeatureSet | None:
        """The entry's features read row by row from its file (:class:`FileRows`), its
        checksum checked by streaming the file (:func:`~carttrack.cache.check_npz_streaming`:
        the keypoints and descriptors are never loaded whole); None when the entry cannot
        be read so (damaged, another image list, no checksum, compressed): the caller then
        loads it whole (which also tells damage from an old format)."""
        try:
            z = check_npz_streaming(path, load=("names", "offsets"))
            offsets = np.asarray(z["offsets"])
            if [str(n) for n in z["names"]] != names or offsets.shape != (len(names) + 1,):
                return None
            kp = npz_member_rows(path, "keypoints_px")
            desc = npz_member_rows(path, "descriptors")
        except (OSError, ValueError, KeyError):
            return None
        if (kp.shape[1:] != (2,) or desc.shape[1:] != (DESCRIPTOR_DIM,) or kp.dtype != np.float32
                or desc.dtype != np.uint8 or len(kp) != len(desc) or int(offsets[-1]) != len(kp)
                or int(offsets[0]) != 0 or np.any(np.diff(offsets) < 0)):
            return None
        log.info("local features from cache %s (checked, read on demand)", path)
        return LocalFeatureSet(tuple(names), offsets.astype(np.int64, copy=False), kp, desc)

    @staticmethod
    def _mapped(path: Path, fs: LocalFeatureSet) -> LocalFeatureSet:
        """``fs`` with its keypoints and descriptors read from its (checked or just
        written) cache entry on demand (:class:`FileRows`: each image's rows copied out
        when asked for, the file's pages left to the page cache: neither held nor
        counted in this process's memory, unlike a memory map, whose touched pages stay
        resident). ``fs`` itself when the entry cannot be read so or does not hold the
        same arrays."""
        try:
            kp = npz_member_rows(path, "keypoints_px")
            desc = npz_member_rows(path, "descriptors")
        except (OSError, ValueError, KeyError):
            return fs
        same = all(m.shape == a.shape and m.dtype == a.dtype and (len(a) == 0 or (np.array_equal(m[:1], a[:1]) and
                                                                               np.array_equal(m[-1:], a[-1:])))
                   for m, a in ((kp, fs.keypoints_px), (desc, fs.descriptors)))
        return LocalFeatureSet(fs.names, fs.offsets, kp, desc) if same else fs

    def video_features(self, video) -> LocalFeatureSet:
        return self.features(video.image_paths, video.names)

    def videos_features(self, videos) -> "LocalFeatureSets":
        """The features of several videos, concatenated in order (the order of a
        retrieval index built from the same list)."""
        return LocalFeatureSet.concatenate([self.video_features(v) for v in videos])
