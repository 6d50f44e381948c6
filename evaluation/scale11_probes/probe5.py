import sys, numpy as np, cv2
sys.path.insert(0, __import__('os').path.dirname(__file__))
from floorfit import basis
from probe5lib import design, ransac_fit
from carttrack.data import load_dataset
from carttrack.cache import default_cache_dir
from carttrack.geometry.odometry import VisualOdometry, R_STATIC
from carttrack.geometry.verification import root_sift, ratio_matches, RANSAC_METHODS
ds = load_dataset('/work/shared/egocart')
vo = VisualOdometry(cache_dir=default_cache_dir())
PITCHES = [float(x) for x in sys.argv[1].split(',')]; WMINS = [float(x) for x in sys.argv[2].split(',')]; THR = float(sys.argv[3]); NS = 500

res = {}
for qid in (2, 4):
    refs = [ds.video(i) for i in ds.labelled_ids if i != qid]
    v = ds.video(qid); cam = vo.camera(refs); K = cam.matrix; Ki = cam.inverse_matrix
    st = vo.steps(v, refs); fs = vo.store.video_features(v)
    dt = np.diff(v.t_s); cand = np.flatnonzero((dt > 0) & (dt < 1.5)) + 1
    steps = cand[np.linspace(0, len(cand) - 1, NS).astype(int)]
    M = []
    for b in steps:
        a = b - 1
        ka, da = fs.get(a); kb, db = fs.get(b)
        iq, ir = ratio_matches(root_sift(db) @ root_sift(da).T, 0.8)
        pa, pb = ka[ir].astype(np.float64), kb[iq].astype(np.float64)
        R = t = None
        if len(pa) >= 12 and st.reason[b] != R_STATIC:
            E, m = cv2.findEssentialMat(pa, pb, K, method=RANSAC_METHODS['usac_fast'], prob=0.999, threshold=1.0, maxIters=500)
            if E is not None and E.shape[0] >= 3:
                _, R, t, _ = cv2.recoverPose(E[:3], pa, pb, K, mask=m.copy())
        if st.reason[b] == R_STATIC:
            R = np.eye(3)
        M.append((np.column_stack([pa, np.ones(len(pa))]) @ Ki.T, np.column_stack([pb, np.ones(len(pb))]) @ Ki.T, R, t))
    for p in PITCHES:
      for WMIN in WMINS:
        n, ez, ex = basis(np.radians(p))
        for var in ('yaw2', 'R2', 'R1', 'R3'):
            rows = []
            for (xr, xq, Re, te), b in zip(M, steps):
                a = b - 1
                dp = v.pos_m[b] - v.pos_m[a]; h0 = v.heading_rad[a]
                fwd = np.cos(h0) * dp[0] + np.sin(h0) * dp[1]; left = -np.sin(h0) * dp[0] + np.cos(h0) * dp[1]
                fl = (xr @ n > WMIN) & (xq @ n > WMIN)
                raw = st.dtheta_rad[b] / cam.yaw_sign if np.isfinite(st.dtheta_rad[b]) else np.nan
                r = None
                if fl.sum() >= 6 and Re is not None and np.isfinite(raw):
                    if var == 'yaw2':
                        R, _ = cv2.Rodrigues(-raw * n)
                    else:
                        R = Re
                    if var == 'R1' and te is not None:
                        U = te.reshape(3, 1) / np.linalg.norm(te)
                    elif var == 'R3':
                        U = np.eye(3)
                    else:
                        U = np.column_stack([ez, ex])
                    if var != 'R1' or te is not None:
                        A, bb, pz = design(xr[fl], xq[fl], R, n)
                        r = ransac_fit(A, bb, pz, THR / cam.focal_px, U)
                if r is None:
                    rows.append((b, fwd, left, np.nan, np.nan, fl.sum(), 0, st.reason[b])); continue
                u, ninl = r
                C = -R.T @ u
                rows.append((b, fwd, left, C @ ez, cam.lateral_sign * (C @ ex), fl.sum(), ninl, st.reason[b]))
            res[(qid, p, WMIN, var)] = np.array(rows, float)
np.save('/tmp/scale11_probe5.npy', res, allow_pickle=True)
for key in sorted({k[1:] for k in res}):
    line = f'pitch {key[0]:+.0f} wmin {key[1]} {key[2]:4s}:'
    for q, o in ((2, 4), (4, 2)):
        C, T = res[(o,) + key], res[(q,) + key]
        ok = np.isfinite(C[:, 3]) & (C[:, 6] >= 8)
        L = np.hypot(C[ok, 1], C[ok, 2]); r = np.hypot(C[ok, 3], C[ok, 4])
        h = np.sum(L * r) / np.sum(r ** 2)
        okq = np.isfinite(T[:, 3]) & (T[:, 6] >= 8)
        Lq = np.hypot(T[okq, 1], T[okq, 2]); e = np.abs(h * np.hypot(T[okq, 3], T[okq, 4]) - Lq)
        line += f' | v{q}: h {h:.3f} valid {okq.mean():.2f} med {np.median(e):.3f} p95 {np.percentile(e,95):.3f} mean {e.mean():.3f}'
    print(line)
