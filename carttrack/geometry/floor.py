"""The floor plane seen by a cart's camera: the metric step of visual odometry.

The camera rides at a fixed height ``h`` above a flat floor, pitched down a little (no
roll). Matches low enough in both frames are floor points, related by the
plane-induced homography ``R + u n^T`` (``u = t / h``, ``n`` the floor normal in the
camera frame from the pitch). With the rotation the essential matrix measured (its
heading change, taken about the floor normal: :func:`turn_about_normal`) the only
unknown is ``u``, two numbers in the floor plane (:func:`floor_displacement`). The
height is calibrated on labelled steps by :func:`trimmed_height`
(:meth:`carttrack.geometry.odometry.VisualOdometry.calibration`).

Camera frame: x right, y down, z forward (OpenCV's).
"""
from __future__ import annotations

import math

import numpy as np

from ..angles import wrap_rad


def floor_basis(pitch_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In the camera frame (x right, y down, z forward) of a camera pitched down by
    ``pitch_rad`` (no roll): the floor normal pointing down ``n``, the cart's forward
    axis ``fwd`` and its right axis ``right`` (unit vectors, orthonormal)."""
    c, s = float(np.cos(pitch_rad)), float(np.sin(pitch_rad))
    return np.array([0.0, c, s]), np.array([0.0, -s, c]), np.array([1.0, 0.0, 0.0])


def turn_about_normal(raw_yaw_rad: float, pitch_rad: float) -> float:
    """The angle ``phi`` of the rotation about the floor normal ``n`` (:func:`floor_basis`)
    whose raw yaw (:func:`~carttrack.geometry.camera.raw_yaw_rad`: ``atan2(R[2, 0], R[2, 2])``)
    is ``raw_yaw_rad``: for ``R = Rodrigues(phi n)``, ``n = (0, c, s)``,
    ``tan(raw) = -c sin(phi) / (cos(phi) + (1 - cos(phi)) s^2)``; ``-raw`` at pitch 0. Of
    the two solutions the one nearer ``-raw``."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    sy, cy = math.sin(raw_yaw_rad), math.cos(raw_yaw_rad)
    # a sin(phi) + b cos(phi) = k
    a, b, k = -c * cy, -sy * c * c, sy * s * s
    r = math.hypot(a, b)
    if r < 1e-12:
        return -raw_yaw_rad
    alpha = math.atan2(a, b)
    d = math.acos(max(-1.0, min(1.0, k / r)))
    sols = [float(wrap_rad(alpha + d)), float(wrap_rad(alpha - d))]
    return min(sols, key=lambda phi: abs(float(wrap_rad(phi + raw_yaw_rad))))


def floor_displacement(rays_r: np.ndarray, rays_q: np.ndarray, raw_yaw_rad: float, pitch_rad: float,
                       threshold: float, min_tan_down: float) -> tuple[float, float, int]:
    """The camera's displacement over its height above the floor between two views from
    matched rays ``(m, 3)`` (normalised image coordinates, ``K^-1 [u, v, 1]``) of the
    earlier (r) and later (q) view: ``(forward, right, inliers)``, forward and right
    along :func:`floor_basis` of the earlier camera (multiply by the height for metres);
    ``(nan, nan, inliers)`` with fewer than two inliers.

    The floor points (at least ``min_tan_down`` below the optical axis in both views: the
    same points at every pitch, so that pitches compare on one set) obey
    ``x_q ~ R x_r + (n . x_r) u`` with ``R`` the rotation about the floor normal ``n`` whose
    raw yaw is ``raw_yaw_rad`` (:func:`turn_about_normal`; the camera's yaw as
    :func:`~carttrack.geometry.camera.raw_yaw_rad` measures it, ``X_q = R X_r + t``) and ``u = t / h`` in the floor plane (two unknowns);
    each point gives two equations linear in ``u``. Every point's own solution is a
    hypothesis; the one with the most points within ``threshold`` (normalised units:
    pixels over the focal length) wins, then least squares on its inliers, twice. The
    camera centre of q in r's frame is ``-R^T u``."""
    import cv2
    n, fwd, right = floor_basis(pitch_rad)
    xr = np.asarray(rays_r, float)
    xq = np.asarray(rays_q, float)
    floor = (xr[:, 1] > min_tan_down) & (xq[:, 1] > min_tan_down)
    w = xr @ n
    floor &= w > 1e-3  # below the horizon of the pitched camera
    if floor.sum() < 2:
        return math.nan, math.nan, int(floor.sum())
    xr, xq, w = xr[floor], xq[floor], w[floor]
    R, _ = cv2.Rodrigues(turn_about_normal(float(raw_yaw_rad), pitch_rad) * n)
    p = xr @ R.T
    U = np.column_stack([fwd, right])  # u = U @ c
    # w (xq_x u_z - u_x) = p_x - xq_x p_z,  w (xq_y u_z - u_y) = p_y - xq_y p_z
    A = np.empty((len(xr), 2, 2))
    A[:, 0, :] = w[:, None] * (xq[:, 0:1] * U[2][None, :] - U[0][None, :])
    A[:, 1, :] = w[:, None] * (xq[:, 1:2] * U[2][None, :] - U[1][None, :])
    b = np.stack([p[:, 0] - xq[:, 0] * p[:, 2], p[:, 1] - xq[:, 1] * p[:, 2]], axis=1)
    solvable = np.abs(np.linalg.det(A)) > 1e-12
    if not solvable.any():
        return math.nan, math.nan, 0
    hyp = np.linalg.solve(A[solvable], b[solvable][..., None])[..., 0]  # (h, 2)

    def residual(c):  # (..., m): the reprojection error in normalised units
        c = np.atleast_2d(c)
        e = np.einsum("mij,hj->hmi", A, c) - b[None]
        den = np.abs(p[:, 2][None, :] + w[None, :] * (c @ U[2])[:, None])
        return np.linalg.norm(e, axis=2) / np.maximum(den, 1e-9)

    inl = residual(hyp) < threshold
    inl = inl[int(np.argmax(inl.sum(axis=1)))]
    c = hyp[0]
    for _ in range(2):
        if inl.sum() < 2:
            return math.nan, math.nan, int(inl.sum())
        c = np.linalg.lstsq(A[inl].reshape(-1, 2), b[inl].reshape(-1), rcond=None)[0]
        inl = residual(c)[0] < threshold
    centre = -R.T @ (U @ c)
    return float(centre @ fwd), float(centre @ right), int(inl.sum())


def trimmed_height(raw_len: np.ndarray, lab_len: np.ndarray, rounds: int = 3) -> float:
    """Least squares of ``lab_len = h * raw_len`` (through the origin), refitted without
    the steps whose residual exceeds 3 times the median absolute residual (a failed
    fit, a mislabelled step), ``rounds`` times. NaN without samples."""
    x = np.asarray(raw_len, float)
    y = np.asarray(lab_len, float)
    keep = np.isfinite(x) & np.isfinite(y)
    h = math.nan
    for _ in range(rounds):
        if keep.sum() < 2 or np.sum(x[keep] ** 2) <= 0:
            return h
        h = float(np.sum(x[keep] * y[keep]) / np.sum(x[keep] ** 2))
        r = np.abs(h * x - y)
        keep = np.isfinite(r) & (r <= 3.0 * max(float(np.median(r[np.isfinite(r)])), 1e-3))
    return h
