"""Trajectory and prediction CSV files: strict reader/writer pairs.

Trajectory file (what ``carttrack run`` and ``carttrack smooth`` write), with a
header row, one row per frame, in time order::

    name,t,x,y,u,v,theta[,cov_xx,cov_xy,cov_yy,sigma_heading_rad]

``t`` in seconds, ``x, y`` in metres, ``(u, v)`` the unit heading vector, ``theta``
the heading in radians (atan2(v, u)); the optional columns are the 2x2 position
covariance (m^2) and the heading standard deviation (rad).

Prediction file (what ``carttrack smooth`` reads, from any localizer): a header naming
``name`` or ``t`` (or both), ``x, y``, and ``u, v`` or ``theta``; optional ``score``
(higher = better), the covariance columns above, and ``rank`` (0 = best) for several
candidates per frame (rows of one frame are contiguous, ranks 0..K-1 in order). Times
must increase strictly from frame to frame. When only ``name`` is given the time is
taken from the EgoCart name (frame / 60 s); when both are given they must agree (within
NAME_T_TOL_S). Every row of one frame has the same ``t``. The covariance columns come as
``cov_xx, cov_xy, cov_yy`` together (``sigma_heading_rad`` optional, only with them).
Ranges: ``|t| <= T_LIMIT_S``, ``|x|, |y| <= COORD_LIMIT_M``, ``|score| <= SCORE_LIMIT``.
A UTF-8 byte-order mark before the header is ignored. Every rule broken is a
:class:`~carttrack.errors.DataError` naming the file and the line.

External odometry (wheel odometry, an IMU, a gyro) in a prediction file: optional
columns ``odom_dtheta`` (rad, heading change since the previous frame),
``odom_dx, odom_dy`` (m, displacement since the previous frame in the previous frame's
body frame: x forward, y left; the two together), ``odom_sigma_theta`` (rad, std of
``odom_dtheta``) and ``odom_sigma_xy`` (m, isotropic std of the displacement). Any
subset with a value column is allowed (``odom_dtheta`` alone: a gyro); a missing sigma
column means :data:`ODOM_SIGMA_THETA_RAD` / :data:`ODOM_SIGMA_XY_M`. Per frame, on its
rank-0 row: an empty cell = no odometry for that step (the tracker falls back to its
motion model); the first frame has no previous frame and must leave them empty; rows of
rank > 0 must leave them empty (odometry belongs to the frame, not to a candidate); a
sigma needs its value in the same row and a value its sigma (where the column exists),
sigmas > 0; ``|odom_dtheta| <= 2 pi`` (wrapped to (-pi, pi]), ``|odom_dx|, |odom_dy| <=
ODOM_STEP_LIMIT_M``. The result is the :class:`~carttrack.odometry.Odometry` of the
returned :class:`Measurements` (``None`` without odometry columns).

Round trip: every file :func:`write_trajectory` writes reads back with
:func:`read_trajectory` (``t`` exactly; positions to 1e-6 m; covariances exactly, after
lifting a singular one to positive definite; empty covariance fields mean unknown).

Measurements file (the per-fold localizations that
:class:`carttrack.protocol.FoldLocalizer` keeps under ``CACHE/measurements``): a
checksummed ``.npz`` (:func:`carttrack.cache.atomic_save_npz`) holding the arrays of a
:class:`~carttrack.measurement.Measurements` under their field names: ``names`` (N
strings), ``t_s`` (N,), ``pos_m`` (N, K, 2), ``heading_rad`` (N, K), ``score`` (N, K),
``valid`` (N, K) bool, ``source`` (a string), and optionally ``cov`` (N, K, 3, 3) and
``ref_index`` (N, K). The geometric evidence and the odometry are not stored (the file
holds a localizer's output, before verification). :func:`save_measurements` and
:func:`load_measurements` round-trip every array exactly; a missing or unknown array, a
damaged file or arrays whose shapes disagree are a :class:`~carttrack.errors.DataError`
naming the file.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from .angles import wrap_rad
from .cache import CorruptCacheEntry, atomic_save_npz, atomic_write_text, load_npz
from .data import COORD_LIMIT_M, LineCounter, name_problem, parse_name, reader_rows, short_repr
from .errors import CarttrackError, DataError
from .measurement import Measurements, Trajectory

TRAJ_COLUMNS = ["name", "t", "x", "y", "u", "v", "theta"]
COV_COLUMNS = ["cov_xx", "cov_xy", "cov_yy", "sigma_heading_rad"]
POS_COV_COLUMNS = COV_COLUMNS[:3]
UNIT_TOL = 0.05
T_LIMIT_S = 1e10            # |t| at most this (unix times fit; 1e300 does not)
SCORE_LIMIT = 1e6           # |score|
VAR_LIMIT = 1e30            # a variance (m^2, rad^2) at most this: beyond it means "no idea" (written as unknown)
NAME_T_TOL_S = 1e-3         # an EgoCart name's time (frame / 60) and the t column may differ by this much
COV_FLOOR_ABS = 1e-12       # written covariances: eigenvalues lifted to at least this (m^2, rad^2) ...
COV_FLOOR_REL = 1e-9        # ... and this fraction of the largest, so the file reads back positive definite
ODOM_COLUMNS = ["odom_dtheta", "odom_dx", "odom_dy", "odom_sigma_theta", "odom_sigma_xy"]
ODOM_SIGMA_THETA_RAD = math.radians(1.0)  # odom_dtheta's std when the file has no odom_sigma_theta column
ODOM_SIGMA_XY_M = 0.05      # the displacement's std when the file has no odom_sigma_xy column
ODOM_STEP_LIMIT_M = 1e3     # |odom_dx|, |odom_dy| at most this


def _num(x: float) -> str:
    """Shortest text that reads back as exactly ``x``."""
    return repr(float(x))


def write_trajectory(path: str | Path, traj: Trajectory) -> Path:
    """Write a trajectory CSV atomically (see the module doc for the format).

    Everything written reads back with :func:`read_trajectory`: ``t`` and the
    covariance are written exactly; a singular or slightly indefinite covariance is
    lifted to the smallest positive definite one (eigenvalues at least
    ``COV_FLOOR_ABS`` and ``COV_FLOOR_REL`` of the largest); a frame whose covariance
    is not finite (or beyond ``VAR_LIMIT``) gets empty covariance fields (unknown). A
    position beyond ``COORD_LIMIT_M`` (a diverged tracker) is an error: nothing is written."""
    from .trackers.common import ensure_psd
    cols = TRAJ_COLUMNS + (COV_COLUMNS if traj.cov is not None else [])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    u, v = np.cos(traj.heading_rad), np.sin(traj.heading_rad)
    far = ~(np.abs(traj.pos_m) <= COORD_LIMIT_M).all(axis=1)
    if far.any():
        i = int(np.argmax(far))
        raise CarttrackError(f"{path}: not written: frame {traj.names[i]} is at ({traj.pos_m[i, 0]:.4g}, "
                             f"{traj.pos_m[i, 1]:.4g}) m, beyond the +-{COORD_LIMIT_M:g} m that a trajectory "
                             "file may hold (the tracker diverged)")
    cov = None
    if traj.cov is not None:
        cov = np.asarray(traj.cov, float).copy()
        ok = np.isfinite(cov).all(axis=(1, 2))
        if ok.any():
            cov[ok] = ensure_psd(cov[ok], COV_FLOOR_ABS, rel=COV_FLOOR_REL)
        ok &= (np.abs(cov) <= VAR_LIMIT).all(axis=(1, 2))
    for i, name in enumerate(traj.names):
        row = [name, _num(traj.t_s[i]), f"{traj.pos_m[i, 0]:.6f}", f"{traj.pos_m[i, 1]:.6f}",
               f"{u[i]:.6f}", f"{v[i]:.6f}", f"{traj.heading_rad[i]:.6f}"]
        if cov is not None:
            c = cov[i]
            row += ([_num(c[0, 0]), _num(c[0, 1]), _num(c[1, 1]), _num(math.sqrt(c[2, 2]))]
                    if ok[i] else ["", "", "", ""])
        w.writerow(row)
    return atomic_write_text(path, buf.getvalue())


def _float(path, lineno, row, col, limit: float) -> float:
    s = row.get(col)
    if s is None or s.strip() == "":
        raise DataError(path, f"column {col!r} is empty", line=lineno)
    try:
        x = float(s)
    except ValueError:
        raise DataError(path, f"column {col!r} is not a number: {s[:40]!r}", line=lineno) from None
    if not math.isfinite(x):
        raise DataError(path, f"column {col!r} is NaN or infinite", line=lineno)
    if abs(x) > limit:
        raise DataError(path, f"column {col!r} is out of range: {x:.4g} (|{col}| at most {limit:g})", line=lineno)
    return x


def _rows(path: Path, text: str):
    """(line number, dict) of the data rows and the header; csv errors as DataError."""
    counter = LineCounter(text.splitlines(keepends=True))
    reader = csv.DictReader(counter)
    try:
        fieldnames = reader.fieldnames
    except csv.Error as e:
        raise DataError(path, f"malformed CSV: {e}", line=counter.taken) from None
    cols = [c.strip() for c in (fieldnames or [])]
    reader.fieldnames = cols
    return cols, reader_rows(path, reader, counter)


def read_predictions(path: str | Path, source: str | None = None, allow_unknown_cov: bool = False) -> Measurements:
    """Read a prediction (or trajectory) CSV into :class:`Measurements`.

    ``allow_unknown_cov``: rows whose covariance fields are all empty (a frame written
    with unknown covariance) get a NaN covariance instead of an error."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a UTF-8 BOM is not part of the first column's name
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read file: {e}") from None
    cols, rows = _rows(path, text)
    if not cols:
        raise DataError(path, "empty file: expected a header row", line=1)
    have = set(cols)
    if len(have) != len(cols):
        raise DataError(path, "header names a column twice", line=1)
    missing = []
    if not ({"name", "t"} & have):
        missing.append("name or t")
    missing += [c for c in ("x", "y") if c not in have]
    if not ({"u", "v"} <= have or "theta" in have):
        missing.append("u,v or theta")
    if missing:
        raise DataError(path, f"missing column(s): {', '.join(missing)} (header: {','.join(cols)[:200]})", line=1)
    if ("u" in have) != ("v" in have):
        raise DataError(path, "header names one of u, v without the other", line=1)
    cov_have = [c for c in COV_COLUMNS if c in have]
    has_cov = set(POS_COV_COLUMNS) <= have
    if cov_have and not has_cov:
        raise DataError(path, f"header names {', '.join(cov_have)} without "
                        f"{', '.join(c for c in POS_COV_COLUMNS if c not in have)}: the position covariance "
                        "needs cov_xx, cov_xy and cov_yy", line=1)
    has_rank = "rank" in have
    odom_have = _odometry_header(path, have)
    frames: list[dict] = []
    for lineno, row in rows:
        if None in row:
            raise DataError(path, "row has more fields than the header", line=lineno)
        if any(v is None for v in row.values()):
            raise DataError(path, "row has fewer fields than the header", line=lineno)
        name = row["name"].strip() if "name" in have else None
        fn = parse_name(name) if name is not None else None
        if "t" in have:
            t = _float(path, lineno, row, "t", T_LIMIT_S)
            if fn is not None and abs(fn.t_s - t) > NAME_T_TOL_S:
                raise DataError(path, f"frame name {name!r} means t={fn.t_s:.6g} s (frame {fn.frame} / 60 Hz) but "
                                f"column t says {t:.6g} s", line=lineno)
        else:
            if fn is None:
                why = name_problem(name)
                raise DataError(path, f"no t column and {name[:60]!r} is not an EgoCart frame name to take the time "
                                f"from ({why})", line=lineno)
            t = fn.t_s
        x = _float(path, lineno, row, "x", COORD_LIMIT_M)
        y = _float(path, lineno, row, "y", COORD_LIMIT_M)
        if {"u", "v"} <= have:
            u, v = _float(path, lineno, row, "u", 2.0), _float(path, lineno, row, "v", 2.0)
            n = math.hypot(u, v)
            if abs(n - 1.0) > UNIT_TOL:
                raise DataError(path, f"heading (u, v) has length {n:.4g}; it must be a unit vector", line=lineno)
            h = math.atan2(v, u)
            if "theta" in have:
                th = _float(path, lineno, row, "theta", COORD_LIMIT_M)
                if abs(wrap_rad(th - h)) > 0.01:
                    raise DataError(path, "theta disagrees with atan2(v, u)", line=lineno)
        else:
            h = _float(path, lineno, row, "theta", COORD_LIMIT_M)
        score = _float(path, lineno, row, "score", SCORE_LIMIT) if "score" in have else 0.0
        cov = None
        if has_cov:
            if allow_unknown_cov and all(row[c].strip() == "" for c in cov_have):
                cov = np.full((3, 3), np.nan)
            else:
                cxx, cxy, cyy = (_float(path, lineno, row, c, VAR_LIMIT) for c in POS_COV_COLUMNS)
                if cxx <= 0 or cyy <= 0 or cxx * cyy - cxy * cxy <= 0:
                    raise DataError(path, "position covariance is not positive definite", line=lineno)
                sh = (_float(path, lineno, row, "sigma_heading_rad", math.sqrt(VAR_LIMIT))
                      if "sigma_heading_rad" in have else math.pi)
                if sh <= 0:
                    raise DataError(path, "sigma_heading_rad must be positive", line=lineno)
                cov = np.array([[cxx, cxy, 0.0], [cxy, cyy, 0.0], [0.0, 0.0, sh * sh]])
        rank = 0
        if has_rank:
            r = _float(path, lineno, row, "rank", 1e6)
            if r != int(r) or r < 0:
                raise DataError(path, f"rank must be a non-negative integer, got {row['rank'][:20]!r}", line=lineno)
            rank = int(r)
        key = name if name is not None else row["t"].strip()
        cand = (x, y, h, score, cov)
        odom = _odometry_cells(path, lineno, row, odom_have, rank, first=not frames) if odom_have else None
        if rank == 0:
            if name is not None and frames and frames[-1]["key"] == key:
                raise DataError(path, f"duplicate frame {short_repr(key)}", line=lineno)
            if frames and t <= frames[-1]["t"]:
                what = "duplicate" if t == frames[-1]["t"] else "unsorted"
                raise DataError(path, f"{what} time t={t:.10g}: times must increase from frame to frame "
                                f"(previous frame t={frames[-1]['t']:.10g})", line=lineno)
            frames.append({"key": key, "name": name, "t": t, "cands": [cand], "line": lineno, "odom": odom})
        else:
            if not frames or frames[-1]["key"] != key:
                raise DataError(path, f"rank {rank} row for frame {short_repr(key)} does not follow its rank 0 row",
                                line=lineno)
            if rank != len(frames[-1]["cands"]):
                raise DataError(path, f"rank {rank} out of order: expected {len(frames[-1]['cands'])}", line=lineno)
            if t != frames[-1]["t"]:
                raise DataError(path, f"rank {rank} row has t={t:.10g} but its rank 0 row has "
                                f"t={frames[-1]['t']:.10g}", line=lineno)
            frames[-1]["cands"].append(cand)
    if not frames:
        raise DataError(path, "no data rows")
    names = [f["name"] if f["name"] is not None else f["key"] for f in frames]
    if len(set(names)) != len(names):
        seen = set()
        for f, nm in zip(frames, names):
            if nm in seen:
                raise DataError(path, f"duplicate frame {short_repr(nm)}", line=f["line"])
            seen.add(nm)
    n, k = len(frames), max(len(f["cands"]) for f in frames)
    pos = np.zeros((n, k, 2))
    head = np.zeros((n, k))
    score = np.full((n, k), -np.inf)
    valid = np.zeros((n, k), bool)
    cov = np.tile(np.eye(3), (n, k, 1, 1)) if has_cov else None
    for i, f in enumerate(frames):
        for j, (x, y, h, s, c) in enumerate(f["cands"]):
            pos[i, j] = (x, y)
            head[i, j] = h
            score[i, j] = s
            valid[i, j] = True
            if cov is not None:
                cov[i, j] = c
    score[~valid] = np.nanmin(score[valid]) if valid.any() else 0.0
    odometry = _odometry(frames, path) if odom_have else None
    return Measurements(tuple(names), np.array([f["t"] for f in frames]), pos, head, score, valid, cov,
                        None, source or f"file:{path.name}" + (":scored" if "score" in have else ""),
                        odometry=odometry)


def _odometry_header(path: Path, have: set) -> set:
    """The odometry columns of a header (empty set: none), checked for their pairings."""
    od = {c for c in ODOM_COLUMNS if c in have}
    if not od:
        return od
    if ("odom_dx" in od) != ("odom_dy" in od):
        raise DataError(path, "header names one of odom_dx, odom_dy without the other", line=1)
    if "odom_sigma_theta" in od and "odom_dtheta" not in od:
        raise DataError(path, "header names odom_sigma_theta without odom_dtheta", line=1)
    if "odom_sigma_xy" in od and "odom_dx" not in od:
        raise DataError(path, "header names odom_sigma_xy without odom_dx, odom_dy", line=1)
    return od


def _odometry_cells(path: Path, lineno: int, row: dict, od: set, rank: int, first: bool):
    """(dtheta, sigma_theta, dx, dy, sigma_xy) of one row, NaN where empty."""
    cell = {c: row[c].strip() for c in od}
    nan = math.nan
    if all(v == "" for v in cell.values()):
        return (nan,) * 5
    given = ", ".join(c for c in ODOM_COLUMNS if cell.get(c))
    if rank > 0:
        raise DataError(path, f"rank {rank} row has odometry ({given}): odometry belongs to the frame's rank 0 row",
                        line=lineno)
    if first:
        raise DataError(path, f"the first frame has odometry ({given}), but it has no previous frame: leave the "
                        "odom_* cells of the first frame empty", line=lineno)
    out = [nan] * 5
    if cell.get("odom_dtheta"):
        out[0] = float(wrap_rad(_float(path, lineno, row, "odom_dtheta", 2 * math.pi)))
        out[1] = ODOM_SIGMA_THETA_RAD
    if "odom_sigma_theta" in od:
        if bool(cell["odom_sigma_theta"]) != bool(cell["odom_dtheta"]):
            raise DataError(path, "odom_dtheta and odom_sigma_theta must be given together (both empty: no rotation "
                            "for this step)", line=lineno)
        if cell["odom_sigma_theta"]:
            out[1] = _float(path, lineno, row, "odom_sigma_theta", 2 * math.pi)
            if out[1] <= 0:
                raise DataError(path, "odom_sigma_theta must be positive", line=lineno)
    if "odom_dx" in od:
        if bool(cell["odom_dx"]) != bool(cell["odom_dy"]):
            raise DataError(path, "odom_dx and odom_dy must be given together (both empty: no displacement for this "
                            "step)", line=lineno)
        if cell["odom_dx"]:
            out[2] = _float(path, lineno, row, "odom_dx", ODOM_STEP_LIMIT_M)
            out[3] = _float(path, lineno, row, "odom_dy", ODOM_STEP_LIMIT_M)
            out[4] = ODOM_SIGMA_XY_M
        if "odom_sigma_xy" in od:
            if bool(cell["odom_sigma_xy"]) != bool(cell["odom_dx"]):
                raise DataError(path, "odom_dx, odom_dy and odom_sigma_xy must be given together", line=lineno)
            if cell["odom_sigma_xy"]:
                out[4] = _float(path, lineno, row, "odom_sigma_xy", ODOM_STEP_LIMIT_M)
                if out[4] <= 0:
                    raise DataError(path, "odom_sigma_xy must be positive", line=lineno)
    return tuple(out)


def _odometry(frames: list[dict], path: Path):
    from .odometry import Odometry
    a = np.array([f["odom"] for f in frames], float).reshape(len(frames), 5)
    n = len(frames)
    nan = np.full(n, np.nan)
    return Odometry(a[:, 0], a[:, 1], a[:, 2:4].copy(), a[:, 4], nan.copy(), nan.copy(), f"file:{path.name}")


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a trajectory CSV (one row per frame) as written by :func:`write_trajectory`."""
    m = read_predictions(path, allow_unknown_cov=True)
    if m.k != 1:
        raise DataError(path, f"a trajectory has one row per frame; this file has up to {m.k} ranks")
    return m.best()


# --- TUM trajectories (storemap) ------------------------------------------------------------
#
# The TUM RGB-D trajectory format, as evo (``evo_ape tum ...``) reads it: one pose per
# line, ``timestamp tx ty tz qx qy qz qw``, fields separated by spaces, lines starting
# with ``#`` are comments. carttrack writes z = 0 and the heading as a rotation about +z
# (``qx = qy = 0, qz = sin(theta/2), qw = cos(theta/2)``), every number as the shortest
# text that reads back exactly, after one comment line naming the columns.
# :func:`read_tum` is strict: exactly 8 numeric fields per line, finite, ``|t| <=
# T_LIMIT_S``, ``|x|, |y|, |z| <= COORD_LIMIT_M``, a unit quaternion (within UNIT_TOL),
# a floor pose (the rotation tilts +z by at most TUM_MAX_TILT_DEG; heading = the yaw of
# the rotation's x axis on the floor; z is not used), timestamps strictly increasing,
# at least one pose. The timestamp's text names each frame. Round trip:
# :func:`read_tum` of :func:`write_tum` gives t, x, y exactly and theta to 1e-12 rad.

TRAJECTORY_FORMATS = ("csv", "tum")
TUM_HEADER = "# timestamp tx ty tz qx qy qz qw (carttrack: z = 0, heading as a rotation about +z)"
TUM_MAX_TILT_DEG = 10.0
TUM_SUFFIXES = (".tum", ".txt")


def write_tum(path: str | Path, traj: Trajectory) -> Path:
    """Write ``traj`` as a TUM trajectory file atomically (see above)."""
    far = ~(np.abs(traj.pos_m) <= COORD_LIMIT_M).all(axis=1)
    if far.any():
        i = int(np.argmax(far))
        raise CarttrackError(f"{path}: not written: frame {traj.names[i]} is at ({traj.pos_m[i, 0]:.4g}, "
                             f"{traj.pos_m[i, 1]:.4g}) m, beyond the +-{COORD_LIMIT_M:g} m that a trajectory "
                             "file may hold (the tracker diverged)")
    half = 0.5 * np.asarray(traj.heading_rad, float)
    lines = [TUM_HEADER]
    for t, (x, y), qz, qw in zip(traj.t_s, traj.pos_m, np.sin(half), np.cos(half)):
        lines.append(" ".join((_num(t), _num(x), _num(y), "0.0", "0.0", "0.0", _num(qz), _num(qw))))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_trajectory_as(path: str | Path, traj: Trajectory, fmt: str = "csv") -> Path:
    """``write_trajectory`` (csv) or :func:`write_tum` (tum)."""
    if fmt == "csv":
        return write_trajectory(path, traj)
    if fmt == "tum":
        return write_tum(path, traj)
    raise ValueError(f"unknown trajectory format {fmt!r}; choose from {', '.join(TRAJECTORY_FORMATS)}")


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file (strict; see above) as a :class:`Trajectory`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read file: {e}") from None
    names, ts, pos, head = [], [], [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = s.split()
        if len(fields) != 8:
            hint = " (comma-separated? TUM fields are separated by spaces)" if "," in s else ""
            raise DataError(path, f"TUM line has {len(fields)} fields; expected 8: timestamp tx ty tz qx qy qz qw"
                            + hint, line=lineno)
        try:
            v = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_float(f))
            raise DataError(path, f"TUM field is not a number: {short_repr(bad, 30)}", line=lineno) from None
        if not all(math.isfinite(x) for x in v):
            raise DataError(path, "TUM line has a NaN or infinite value", line=lineno)
        t, x, y, z, qx, qy, qz, qw = v
        if abs(t) > T_LIMIT_S:
            raise DataError(path, f"timestamp out of range: |t| must be at most {T_LIMIT_S:g} s", line=lineno)
        if max(abs(x), abs(y), abs(z)) > COORD_LIMIT_M:
            raise DataError(path, f"position out of range: |tx|, |ty|, |tz| must be at most {COORD_LIMIT_M:g} m",
                            line=lineno)
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if abs(n - 1.0) > UNIT_TOL:
            raise DataError(path, f"quaternion (qx qy qz qw) has norm {n:.4g}; it must be a unit quaternion "
                            f"(within {UNIT_TOL})", line=lineno)
        qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, r22))))
        if tilt > TUM_MAX_TILT_DEG:
            raise DataError(path, f"not a floor pose: the rotation tilts +z by {tilt:.1f} deg (at most "
                            f"{TUM_MAX_TILT_DEG:g}: carttrack reads 3-DOF poses, heading about +z)", line=lineno)
        if ts and t <= ts[-1]:
            what = "duplicate" if t == ts[-1] else "unsorted"
            raise DataError(path, f"{what} timestamp {t:.10g}: timestamps must increase from line to line "
                            f"(previous {ts[-1]:.10g})", line=lineno)
        names.append(fields[0])
        ts.append(t)
        pos.append((x, y))
        head.append(math.atan2(2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qy * qy + qz * qz)))
    if not ts:
        raise DataError(path, "no poses: expected lines 'timestamp tx ty tz qx qy qz qw'")
    return Trajectory(tuple(names), np.array(ts), np.array(pos, float).reshape(-1, 2), np.array(head),
                      source=f"file:{path.name}:tum")


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def read_tum_predictions(path: str | Path) -> Measurements:
    """A TUM file as one candidate per frame (score 0), for ``carttrack smooth``."""
    tr = read_tum(path)
    n = len(tr)
    return Measurements(tr.names, tr.t_s, tr.pos_m[:, None, :].copy(), tr.heading_rad[:, None].copy(),
                        np.zeros((n, 1)), np.ones((n, 1), bool), None, None, tr.source)


MEASUREMENT_ARRAYS = ("names", "t_s", "pos_m", "heading_rad", "score", "valid", "source")
OPTIONAL_MEASUREMENT_ARRAYS = ("cov", "ref_index")


def save_measurements(path: str | Path, m: Measurements) -> Path:
    """Write ``m`` as a measurements file, atomically (see the module doc)."""
    arrays = dict(names=np.array(m.names), t_s=m.t_s, pos_m=m.pos_m, heading_rad=m.heading_rad, score=m.score,
                  valid=m.valid, source=np.array(m.source))
    if m.cov is not None:
        arrays["cov"] = m.cov
    if m.ref_index is not None:
        arrays["ref_index"] = m.ref_index
    return atomic_save_npz(path, **arrays)


def load_measurements(path: str | Path) -> Measurements:
    """Read a measurements file written by :func:`save_measurements` (see the module doc)."""
    path = Path(path)
    try:
        z = load_npz(path)
    except FileNotFoundError:
        raise DataError(path, "measurements file does not exist") from None
    except CorruptCacheEntry as e:
        raise DataError(path, f"not a readable measurements file ({e})") from None
    missing = [k for k in MEASUREMENT_ARRAYS if k not in z]
    unknown = sorted(set(z) - set(MEASUREMENT_ARRAYS) - set(OPTIONAL_MEASUREMENT_ARRAYS))
    if missing or unknown:
        raise DataError(path, "not a measurements file: " + "; ".join(
            ([f"missing array(s) {', '.join(missing)}"] if missing else [])
            + ([f"unknown array(s) {', '.join(unknown)}"] if unknown else [])))
    if z["valid"].dtype != bool or z["names"].ndim != 1 or z["source"].ndim != 0:
        raise DataError(path, "not a measurements file: valid must be bool, names a list, source one string")
    try:
        return Measurements(tuple(str(n) for n in z["names"]), z["t_s"], z["pos_m"], z["heading_rad"], z["score"],
                            z["valid"], z.get("cov"), z.get("ref_index"), str(z["source"]))
    except ValueError as e:
        raise DataError(path, f"inconsistent measurements: {e}") from None
