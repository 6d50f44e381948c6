"""New footage: a folder of frames or a video file, as a :class:`~carttrack.data.Video`
(unlabelled) that the localizers and trackers take like a dataset's video.

* **A folder of frames** (``.jpg``, ``.jpeg``, ``.png``; other files are ignored).
  Times come from a ``times.csv`` beside the frames when there is one: a header
  ``name,t``, one row per frame, ``name`` a file in the folder, ``t`` in seconds,
  finite, strictly increasing down the file; every image of the folder must be listed
  (a frame without a time is an error, not skipped). Without ``times.csv`` every
  image must have an EgoCart frame name (``[VIDEO(L|R)]FRAME.jpg``), ``t = FRAME / 60``
  s; the frames are sorted by time and two frames at one time are an error.
* **A video file** (anything OpenCV's ``VideoCapture`` opens: ``.mp4``, ``.avi``,
  ``.mkv``, ``.mov``, ...). Every ``every``-th frame is kept; its time is the stream's
  presentation time (``CAP_PROP_POS_MSEC``), or ``index / fps`` when the container
  gives no increasing times. The kept frames are written once, resized to the
  descriptor size (256x144, lossless PNG), into ``CACHE/frames/<video sha256>-<every>/``
  (atomically, content-keyed), and read from there like a frame folder; frame ``i``
  of the stream is named ``f<i:08d>.png``.

``every`` keeps every N-th frame of a folder too (after sorting by time).
Every problem is one :class:`~carttrack.errors.DataError` naming the file and the rule.
"""
from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .data import FRAME_RATE_HZ, Video, csv_records, name_problem, parse_name, short_repr
from .errors import DataError

log = logging.getLogger(__name__)

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
VIDEO_EXTS = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
TIMES_FILE = "times.csv"
T_LIMIT_S = 1e10
FRAMES_VERSION = 1


@dataclass
class FrameVideo(Video):
    """A :class:`Video` whose times are given (``times_s``) rather than frame / 60."""

    times_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    origin: str = ""

    @property
    def t_s(self) -> np.ndarray:
        return self.times_s


def load_frames(path: str | Path, every: int = 1, cache_dir: Path | None = None, video_id: int = -1,
                progress: bool = False) -> FrameVideo:
    """The frames at ``path`` (a folder of images or a video file), every ``every``-th."""
    path = Path(path)
    if every < 1:
        raise ValueError("every must be at least 1")
    if not path.exists():
        raise DataError(path, "frames path does not exist (expected a folder of frames or a video file)")
    if path.is_dir():
        return _folder(path, every, video_id)
    if path.suffix.lower() in IMAGE_EXTS:
        raise DataError(path, "frames path is a single image: give the folder that holds the frames")
    return _video_file(path, every, cache_dir, video_id, progress)


def _check_image(p: Path) -> None:
    try:
        st = p.stat()
    except OSError as e:
        raise DataError(p, f"frame cannot be read: {e.strerror or e}") from None
    if st.st_size == 0:
        raise DataError(p, "frame is an empty file")
    if not os.access(p, os.R_OK):
        raise DataError(p, "frame is not readable (permission denied)")


def _folder(folder: Path, every: int, video_id: int) -> FrameVideo:
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."))
    if not images:
        raise DataError(folder, f"no frames in the folder (expected {', '.join(IMAGE_EXTS)} files)")
    times_csv = folder / TIMES_FILE
    if times_csv.is_file():
        names, t = _read_times(times_csv, {p.name for p in images})
        listed = set(names)
        for p in images:
            if p.name not in listed:
                raise DataError(times_csv, f"frame {p.name} of the folder has no time (every frame must be listed)")
        frame = np.arange(len(names), dtype=np.int64)
        origin = f"{folder} (times from {TIMES_FILE})"
    else:
        items = []
        for p in images:
            why = name_problem(p.name)
            if why is not None:
                raise DataError(p, f"{why}; without a {TIMES_FILE} (header name,t) beside the frames, the times come "
                                "from EgoCart frame names")
            items.append((parse_name(p.name).frame, p.name))
        items.sort()
        for a, b in zip(items, items[1:]):
            if a[0] == b[0]:
                raise DataError(folder / b[1], f"frames {a[1]} and {b[1]} share frame number {a[0]} (one time, two "
                                "frames: e.g. left and right camera in one folder)")
        names = [n for _, n in items]
        frame = np.array([f for f, _ in items], np.int64)
        t = frame / FRAME_RATE_HZ
        origin = f"{folder} (times from EgoCart frame names, frame / {FRAME_RATE_HZ:g} s)"
    keep = np.arange(0, len(names), every)
    names = [names[i] for i in keep]
    paths = [folder / n for n in names]
    for p in paths:
        _check_image(p)
    return FrameVideo(video_id, names, frame[keep], paths, times_s=np.asarray(t, float)[keep], origin=origin)


def _read_times(path: Path, images: set[str]) -> tuple[list[str], np.ndarray]:
    names, times = [], []
    seen: dict[str, int] = {}
    header = None
    for lineno, fields in csv_records(path):
        if header is None:
            header = fields
            if header != ["name", "t"]:
                raise DataError(path, f"header must be name,t (got {short_repr(','.join(header))})", line=lineno)
            continue
        if len(fields) != 2:
            raise DataError(path, f"row has {len(fields)} fields; expected 2 (name,t)", line=lineno)
        name, ts = fields
        if name not in images:
            raise DataError(path, f"frame {short_repr(name)} is not an image in {path.parent}", line=lineno)
        if name in seen:
            raise DataError(path, f"frame {short_repr(name)} listed twice (first on line {seen[name]})", line=lineno)
        try:
            t = float(ts)
        except ValueError:
            raise DataError(path, f"t is not a number: {short_repr(ts, 30)}", line=lineno) from None
        if not math.isfinite(t) or abs(t) > T_LIMIT_S:
            raise DataError(path, f"t must be finite and at most {T_LIMIT_S:g} s in magnitude", line=lineno)
        if times and t <= times[-1]:
            raise DataError(path, f"t={t:.10g} does not increase (previous frame t={times[-1]:.10g}): times must "
                            "increase strictly down the file", line=lineno)
        seen[name] = lineno
        names.append(name)
        times.append(t)
    if header is None:
        raise DataError(path, "empty file: expected the header name,t", line=1)
    if not names:
        raise DataError(path, "no rows after the header")
    return names, np.array(times, float)


def _video_file(path: Path, every: int, cache_dir: Path | None, video_id: int, progress: bool) -> FrameVideo:
    import cv2

    from .cache import atomic_write_bytes, atomic_write_text, default_cache_dir, file_sha256
    from .features import IMAGE_SIZE_WH
    if not os.access(path, os.R_OK):
        raise DataError(path, "video file is not readable (permission denied)")
    digest = file_sha256(path)[:16]
    folder = Path(cache_dir or default_cache_dir()) / "frames" / f"v{FRAMES_VERSION}-{digest}-every{every}"
    done = folder / "times.csv"
    if done.is_file():
        try:
            return _folder(folder, 1, video_id)
        except DataError as e:
            log.warning("damaged frame cache %s (%s): decoding the video again", folder, e)
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DataError(path, "not a video OpenCV can open (and not a folder of frames)")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    names, pos_ms, index = [], [], []
    i = 0
    from tqdm.auto import tqdm
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    with tqdm(total=total or None, desc=f"decoding {path.name}", unit="frame", disable=not progress,
              leave=False) as bar:
        while True:
            ok = cap.grab()
            if not ok:
                break
            if i % every == 0:
                ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                ok, img = cap.retrieve()
                if not ok or img is None:
                    raise DataError(path, f"frame {i} of the video does not decode")
                if (img.shape[1], img.shape[0]) != tuple(IMAGE_SIZE_WH):
                    img = cv2.resize(img, tuple(IMAGE_SIZE_WH), interpolation=cv2.INTER_AREA)
                ok, png = cv2.imencode(".png", img)
                if not ok:
                    raise DataError(path, f"frame {i} of the video cannot be stored as PNG")
                name = f"f{i:08d}.png"
                atomic_write_bytes(folder / name, png.tobytes())
                names.append(name)
                pos_ms.append(ms)
                index.append(i)
            i += 1
            bar.update(1)
    cap.release()
    if not names:
        raise DataError(path, "the video has no frames OpenCV can decode")
    t = np.array(pos_ms, float) / 1000.0
    if len(t) > 1 and not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
        if not fps > 0:
            raise DataError(path, "the video gives neither increasing frame times nor a frame rate")
        log.info("%s: the stream's frame times do not increase; using frame index / %.3f fps", path, fps)
        t = np.array(index, float) / fps
    atomic_write_text(done, "name,t\n" + "".join(f"{n},{repr(float(x))}\n" for n, x in zip(names, t)))
    v = _folder(folder, 1, video_id)
    v.origin = f"{path} (every {every} frame(s), times from the stream; frames in {folder})"
    return v


_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def id_problem(s: str) -> str | None:
    """Why ``s`` cannot name a video's output file (None when it can)."""
    if not _ID_RE.match(s):
        return (f"id {short_repr(s)} must be 1-128 letters, digits, '.', '_' or '-', starting with a letter or "
                "digit (it names the output file)")
    return None
