import numpy as np
def basis(pitch):
    n = np.array([0.0, np.cos(pitch), np.sin(pitch)])  # floor normal (down), camera frame; pitch > 0: looking down
    ez = np.array([0, 0, 1.0]); ez = ez - n * (n @ ez); ez /= np.linalg.norm(ez)
    ex = np.cross(n, ez)  # y x z = x (right)
    return n, ez, ex

def fit(xr, xq, R, n, ez, ex, thr_n):
    # xr, xq: (m,3) normalised rays (z=1)
    w = xr @ n
    p = xr @ R.T
    # equations: w*(xq_x*u_z - u_x) = p_x - xq_x p_z ; w*(xq_y*u_z - u_y) = p_y - xq_y p_z ; u = a*ez + b*ex
    A1 = w[:, None] * (xq[:, :1] * np.array([[ez[2], ex[2]]]) - np.array([[ez[0], ex[0]]]))
    A2 = w[:, None] * (xq[:, 1:2] * np.array([[ez[2], ex[2]]]) - np.array([[ez[1], ex[1]]]))
    b1 = p[:, 0] - xq[:, 0] * p[:, 2]
    b2 = p[:, 1] - xq[:, 1] * p[:, 2]
    A = np.stack([A1, A2], 1)  # (m,2,2)
    bb = np.stack([b1, b2], 1)  # (m,2)
    det = np.linalg.det(A)
    good = np.abs(det) > 1e-12
    if good.sum() == 0:
        return None
    hyp = np.linalg.solve(A[good], bb[good][..., None])[..., 0]  # (h,2)
    res = np.einsum('mij,hj->hmi', A, hyp) - bb[None]  # (h,m,2)
    # residual approx in normalised units / p_z scale
    r = np.linalg.norm(res, axis=2) / np.abs(p[:, 2])[None]
    score = (r < thr_n).sum(1)
    j = int(np.argmax(score)); inl = r[j] < thr_n
    if inl.sum() < 2:
        return None
    AA = A[inl].reshape(-1, 2); BB = bb[inl].reshape(-1)
    ab, *_ = np.linalg.lstsq(AA, BB, rcond=None)
    r2 = np.linalg.norm((A @ ab) - bb, axis=1) / np.abs(p[:, 2])
    inl = r2 < thr_n
    AA = A[inl].reshape(-1, 2); BB = bb[inl].reshape(-1)
    ab, *_ = np.linalg.lstsq(AA, BB, rcond=None)
    return ab, int(inl.sum())

