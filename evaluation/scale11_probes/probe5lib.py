import numpy as np
def design(xr, xq, R, n):
    w = xr @ n; p = xr @ R.T
    # rows: w*(xq_x u_z - u_x) = p_x - xq_x p_z ; w*(xq_y u_z - u_y) = p_y - xq_y p_z  (u 3-vector)
    A = np.zeros((len(xr), 2, 3)); A[:, 0, 0] = -w; A[:, 0, 2] = w * xq[:, 0]; A[:, 1, 1] = -w; A[:, 1, 2] = w * xq[:, 1]
    b = np.stack([p[:, 0] - xq[:, 0] * p[:, 2], p[:, 1] - xq[:, 1] * p[:, 2]], 1)
    return A, b, np.abs(p[:, 2])

def ransac_fit(A, b, pz, thr, basisU):
    # u = basisU @ c, c of dim k (1, 2 or 3); 1-point hypotheses (lstsq of each point's 2 equations), exhaustive
    Ak = A @ basisU  # (m,2,k)
    hyp = np.array([np.linalg.lstsq(Ak[i], b[i], rcond=None)[0] for i in range(len(A))])
    r = np.linalg.norm(np.einsum('mij,hj->hmi', Ak, hyp) - b[None], axis=2) / pz[None]
    sc = (r < thr).sum(1); j = int(np.argmax(sc)); inl = r[j] < thr
    for _ in range(2):
        if inl.sum() < 2: return None
        c = np.linalg.lstsq(Ak[inl].reshape(-1, Ak.shape[2]), b[inl].reshape(-1), rcond=None)[0]
        inl = np.linalg.norm(Ak @ c - b, axis=1) / pz < thr
    return basisU @ c, int(inl.sum())

