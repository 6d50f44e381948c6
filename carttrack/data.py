"""EgoCart-style datasets: an ``images/`` folder plus list CSVs.

List formats (no header, comma separated, one frame per row; the format of a list
is set by its first row and every row must follow it):

* blind:     ``NAME``
* 3-DOF:     ``NAME, x, y, u, v[, c]`` - position in metres, unit heading vector (u, v),
  optional integer zone c;
* 6-DOF:     ``NAME, x, y, z, qw, qx, qy, qz`` - camera position and orientation
  (unit quaternion, camera-to-world, optical axis = camera +z). Reduced to 3-DOF as
  in the paper (section III-A): PCA of the camera positions of every 6-DOF list of the
  dataset together (one basis, so all poses share one floor frame), position = the
  first two principal components, heading = the optical axis projected on that plane.
  A dataset cannot mix 6-DOF and 3-DOF lists (their frames differ).

Frame names: ``4L012340.jpg`` is video 4, left camera, frame 12340 of a 60 Hz clock;
a name with no video prefix (``018020.jpg``) is video 0. ``t = frame / 60`` seconds.
Frame numbers lie in 0..FRAME_MAX, video numbers in 0..VIDEO_MAX, coordinates within
COORD_LIMIT_M; a UTF-8 byte-order mark at the start of a list is ignored.
Frames of a video are sorted by time; gaps are kept as they are.

Nothing here writes into the dataset folder.
"""
from __future__ import annotations

import csv
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .angles import heading_from_uv
from .errors import DataError

log = logging.getLogger(__name__)

FRAME_RATE_HZ = 60.0       # the clock of the frame numbers: t = frame / FRAME_RATE_HZ seconds
FRAME_STEP = 20            # EgoCart keeps every 20th frame of that clock (3 fps)
IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX = 256, 144   # the size of the EgoCart frames
NAME_RE = re.compile(r"^(?:(\d+)([LR]))?(\d+)\.(jpg|jpeg|png)$", re.IGNORECASE)
UNIT_TOL = 0.05  # |(u, v)| or |q| may differ from 1 by at most this much


@dataclass(frozen=True)
class FrameName:
    name: str
    video: int
    frame: int

    @property
    def t_s(self) -> float:
        return self.frame / FRAME_RATE_HZ


FRAME_MAX = 10 ** 9 - 1   # frame numbers 0..FRAME_MAX (193 days at 60 Hz)
VIDEO_MAX = 9999
COORD_LIMIT_M = 1e6       # |x|, |y|, |z| of a pose: a store is far smaller than 1000 km


def name_problem(name: str) -> str | None:
    """Why ``name`` is not an EgoCart frame name (None when it is one)."""
    m = NAME_RE.match(name)
    if not m:
        return (f"bad frame name {short_repr(name)}: expected [VIDEO(L|R)]FRAME.jpg, e.g. 4L012340.jpg or "
                "018020.jpg")
    if int(m.group(3)) > FRAME_MAX:
        return f"frame number of {short_repr(name)} is out of range (0..{FRAME_MAX})"
    if m.group(1) is not None and int(m.group(1)) > VIDEO_MAX:
        return f"video number of {short_repr(name)} is out of range (0..{VIDEO_MAX})"
    return None


def frame_name(video: int, frame: int) -> str:
    """The EgoCart image name of a frame: ``{frame:06d}.jpg`` for video 0, else
    ``{video}L{frame:06d}.jpg`` (the inverse of :func:`parse_name`)."""
    return f"{frame:06d}.jpg" if video == 0 else f"{video}L{frame:06d}.jpg"


def short_repr(s: str, n: int = 60) -> str:
    return repr(s if len(s) <= n else s[:n] + "...")


def parse_name(name: str) -> FrameName | None:
    """The video and frame of an EgoCart frame name; None when it is not one (see
    :func:`name_problem` for why)."""
    if name_problem(name) is not None:
        return None
    m = NAME_RE.match(name)
    video = int(m.group(1)) if m.group(1) is not None else 0
    return FrameName(name, video, int(m.group(3)))


@dataclass
class Video:
    """The frames of one video, sorted by time. Label arrays are None when blind."""

    video_id: int
    names: list[str]
    frame: np.ndarray
    image_paths: list[Path]
    pos_m: np.ndarray | None = None
    heading_rad: np.ndarray | None = None
    zone: np.ndarray | None = None
    sources: list[str] = field(default_factory=list)

    @property
    def t_s(self) -> np.ndarray:
        return self.frame / FRAME_RATE_HZ

    @property
    def labelled(self) -> bool:
        return self.pos_m is not None

    def __len__(self) -> int:
        return len(self.names)


@dataclass
class Dataset:
    root: Path
    videos: dict[int, Video]

    @property
    def labelled_ids(self) -> list[int]:
        return sorted(v for v, vid in self.videos.items() if vid.labelled)

    @property
    def blind_ids(self) -> list[int]:
        return sorted(v for v, vid in self.videos.items() if not vid.labelled)

    def video(self, video_id: int) -> Video:
        if video_id not in self.videos:
            raise DataError(self.root, f"no video {video_id} in this dataset (videos: "
                            f"{', '.join(map(str, sorted(self.videos)))})")
        return self.videos[video_id]


@dataclass
class _Row:
    name: str
    line: int
    path: Path
    values: list[float] | None  # None for blind rows
    zone: int | None = None


def _read_list(path: Path) -> tuple[str, list[_Row]]:
    """Read one list CSV; returns its kind ('blind', '3dof', '6dof') and rows."""
    kind = None
    rows: list[_Row] = []
    for lineno, fields in csv_records(path, "list"):
        n = len(fields)
        this = {1: "blind", 5: "3dof", 6: "3dof", 8: "6dof"}.get(n)
        if this is None:
            raise DataError(path, f"malformed row: {n} fields; expected 1 (NAME), 5 or 6 "
                            "(NAME, x, y, u, v[, c]) or 8 (NAME, x, y, z, qw, qx, qy, qz)", line=lineno)
        if kind is None:
            kind = this
        elif this != kind:
            raise DataError(path, f"malformed row: {n} fields, but the list's first row makes it a "
                            f"{kind} list", line=lineno)
        name = fields[0]
        problem = name_problem(name)
        if problem is not None:
            raise DataError(path, problem, line=lineno)
        if kind == "blind":
            rows.append(_Row(name, lineno, path, None))
            continue
        nnum = 4 if kind == "3dof" else 7
        try:
            vals = [float(f) for f in fields[1:1 + nnum]]
        except ValueError:
            shown = ", ".join(short_repr(f, 20) for f in fields[1:1 + nnum])
            raise DataError(path, f"malformed row: non-numeric value in [{shown}]",
                            line=lineno) from None
        if not all(math.isfinite(x) for x in vals):
            raise DataError(path, "malformed row: NaN or infinite value", line=lineno)
        npos = 2 if kind == "3dof" else 3
        if any(abs(x) > COORD_LIMIT_M for x in vals[:npos]):
            raise DataError(path, f"position out of range: |coordinate| must be at most {COORD_LIMIT_M:g} m",
                            line=lineno)
        zone = None
        if kind == "3dof":
            norm = math.hypot(vals[2], vals[3])
            if abs(norm - 1.0) > UNIT_TOL:
                raise DataError(path, f"heading vector (u, v) has length {norm:.4g}; it must be a "
                                f"unit vector (within {UNIT_TOL})", line=lineno)
            if n == 6:
                try:
                    zone = int(fields[5])
                except ValueError:
                    raise DataError(path, f"zone c must be an integer, got {short_repr(fields[5], 20)}",
                                    line=lineno) from None
        else:
            norm = math.sqrt(sum(q * q for q in vals[3:7]))
            if abs(norm - 1.0) > UNIT_TOL:
                raise DataError(path, f"quaternion has norm {norm:.4g}; it must be a unit "
                                f"quaternion (within {UNIT_TOL})", line=lineno)
        rows.append(_Row(name, lineno, path, vals, zone))
    return kind or "blind", rows


class LineCounter:
    """Iterates lines and counts them: when the csv module fails on a record, the line it
    was parsing is the last one it took (``csv`` itself counts differently by case)."""

    def __init__(self, lines):
        self._it = iter(lines)
        self.taken = 0

    def __iter__(self):
        return self

    def __next__(self):
        line = next(self._it)
        self.taken += 1
        return line


def reader_rows(path: Path, reader, counter: "LineCounter"):
    """``(line number, row)`` of a csv reader (plain or Dict) over ``counter``; a csv
    module error (e.g. a field over its size limit) becomes a :class:`DataError` naming
    the file and the line."""
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            raise DataError(path, f"malformed CSV: {e}", line=counter.taken) from None
        yield reader.line_num, row


def csv_rows(path: Path, lines):
    """``(line number, fields)`` of CSV lines (see :func:`reader_rows`)."""
    counter = LineCounter(lines)
    return reader_rows(path, csv.reader(counter), counter)


def csv_records(path: Path, what: str = "file"):
    """``(line number, stripped fields)`` of a UTF-8 CSV file, blank rows left out.

    A BOM is not part of the first field; an unreadable file is a :class:`DataError`
    saying ``cannot read <what>``.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read {what}: {e}") from None
    for lineno, fields in csv_rows(path, text.splitlines()):
        fields = [f.strip() for f in fields]
        if fields and any(f != "" for f in fields):
            yield lineno, fields


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4) in (w, x, y, z) order."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def reduce_6dof(pos_xyz: np.ndarray, quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paper section III-A: 6-DOF camera poses to 3-DOF floor poses.

    Returns (pos_m (N, 2), heading_rad (N,), basis (3, 3) whose rows are the principal
    axes). Signs are fixed so the result does not depend on the SVD's sign choice: each
    axis has its largest component positive, and the basis is right-handed.
    """
    c = pos_xyz - pos_xyz.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    basis = vt.copy()
    for i in range(3):
        j = np.argmax(np.abs(basis[i]))
        if basis[i, j] < 0:
            basis[i] = -basis[i]
    if np.linalg.det(basis) < 0:
        basis[2] = -basis[2]
    pos2 = c @ basis[:2].T
    axis_world = quat_to_matrix(quat_wxyz)[:, :, 2]  # optical axis = camera +z
    proj = axis_world @ basis[:2].T
    heading = np.arctan2(proj[:, 1], proj[:, 0])
    return pos2, heading, basis


def _reduce_poses(lists_read) -> list[tuple[np.ndarray | None, np.ndarray | None]]:
    """(pos_m, heading_rad) of every list. All 6-DOF lists of a dataset are reduced with
    one PCA basis (fitted on their camera positions together), so their poses share one
    floor frame; a 3-DOF list's frame is its own, so 3-DOF and 6-DOF lists cannot be mixed."""
    by_kind = {}
    for lp, kind, _ in lists_read:
        by_kind.setdefault(kind, lp)
    if "3dof" in by_kind and "6dof" in by_kind:
        raise DataError(by_kind["6dof"], f"a 6-DOF list in a dataset with a 3-DOF list ({by_kind['3dof']}): the "
                        "PCA-reduced poses would not be in the 3-DOF list's frame; give one kind of labelled list")
    out: list[tuple[np.ndarray | None, np.ndarray | None]] = []
    six = [np.array([r.values for r in rows], float).reshape(-1, 7) for _, kind, rows in lists_read if kind == "6dof"]
    if six:
        allv = np.concatenate(six)
        if len(allv) < 3:
            raise DataError(by_kind["6dof"], "6-DOF lists need at least 3 rows for the PCA reduction")
        pos6, head6, _ = reduce_6dof(allv[:, :3], allv[:, 3:7])
    at = 0
    for _, kind, rows in lists_read:
        if kind == "3dof":
            v = np.array([r.values for r in rows], float).reshape(-1, 4)
            out.append((v[:, :2], heading_from_uv(v[:, 2], v[:, 3])))
        elif kind == "6dof":
            out.append((pos6[at:at + len(rows)], head6[at:at + len(rows)]))
            at += len(rows)
        else:
            out.append((None, None))
    return out


def find_lists(root: Path) -> list[Path]:
    return sorted(p for p in root.glob("*.csv") if p.is_file())


def load_dataset(root: str | Path, lists: list[str | Path] | None = None, check_images: bool = True) -> Dataset:
    """Load an EgoCart-style folder. ``lists`` defaults to every ``*.csv`` in it."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "dataset folder does not exist")
    img_dir = root / "images"
    if not img_dir.is_dir():
        raise DataError(root, "dataset folder has no images/ subfolder")
    list_paths = [Path(p) if Path(p).is_absolute() else root / p for p in lists] if lists else find_lists(root)
    if not list_paths:
        raise DataError(root, "no list CSV (e.g. training_list.csv) in the dataset folder")
    seen: dict[str, _Row] = {}
    per_video: dict[int, list[tuple[FrameName, _Row, np.ndarray | None, float | None]]] = {}
    lists_read = []
    for lp in list_paths:
        kind, rows = _read_list(lp)
        log.info("%s: %d %s rows", lp, len(rows), kind)
        for r in rows:
            if r.name in seen:
                o = seen[r.name]
                raise DataError(lp, f"duplicate frame name {r.name!r} (first at {o.path}:{o.line})",
                                line=r.line)
            seen[r.name] = r
        lists_read.append((lp, kind, rows))
    poses = _reduce_poses(lists_read)
    for (lp, kind, rows), (pos, head) in zip(lists_read, poses):
        for i, r in enumerate(rows):
            fn = parse_name(r.name)
            per_video.setdefault(fn.video, []).append(
                (fn, r, None if pos is None else pos[i], None if head is None else head[i]))
    videos = {}
    for vid, items in sorted(per_video.items()):
        items.sort(key=lambda it: it[0].frame)
        labelled = [it[2] is not None for it in items]
        if any(labelled) and not all(labelled):
            it = next(it for it in items if it[2] is None)
            raise DataError(it[1].path, f"video {vid} mixes labelled and blind frames; "
                            f"frame {it[0].name} has no label", line=it[1].line)
        frames = np.array([it[0].frame for it in items], dtype=np.int64)
        dup = np.nonzero(np.diff(frames) == 0)[0]
        if len(dup):
            it = items[dup[0] + 1]
            raise DataError(it[1].path, f"two frames of video {vid} share frame number {frames[dup[0]]} "
                            "(e.g. left and right camera); one video must have one frame per time",
                            line=it[1].line)
        paths = [img_dir / it[0].name for it in items]
        if check_images:
            for it, p in zip(items, paths):
                if not p.is_file():
                    raise DataError(it[1].path, f"image {p} is missing", line=it[1].line, frame=it[0].name)
                if not os.access(p, os.R_OK):
                    raise DataError(it[1].path, f"image {p} is not readable (permission denied)", line=it[1].line,
                                    frame=it[0].name)
        v = Video(vid, [it[0].name for it in items], frames, paths,
                  sources=sorted({str(it[1].path) for it in items}))
        if all(labelled):
            v.pos_m = np.array([it[2] for it in items], float)
            v.heading_rad = np.array([it[3] for it in items], float)
            zones = [it[1].zone for it in items]
            v.zone = np.array(zones, dtype=np.int64) if all(z is not None for z in zones) else None
        videos[vid] = v
    return Dataset(root, videos)
