import sys, numpy as np, cv2
sys.path.insert(0, __import__('os').path.dirname(__file__))
from floorfit import basis, fit
from carttrack.data import load_dataset
from carttrack.cache import default_cache_dir
from carttrack.geometry.odometry import VisualOdometry
from carttrack.geometry.verification import root_sift, ratio_matches
ds = load_dataset('/work/shared/egocart')
vo = VisualOdometry(cache_dir=default_cache_dir())
PITCHES = [int(x) for x in sys.argv[1].split(',')]; WMINS = [float(x) for x in sys.argv[2].split(',')]; THR = float(sys.argv[3]); NS = 500
res = {}
for qid in (2, 4):
    refs = [ds.video(i) for i in ds.labelled_ids if i != qid]
    v = ds.video(qid); cam = vo.camera(refs); Ki = cam.inverse_matrix
    st = vo.steps(v, refs); fs = vo.store.video_features(v)
    dt = np.diff(v.t_s)
    cand = np.flatnonzero((dt > 0) & (dt < 1.5)) + 1
    steps = cand[np.linspace(0, len(cand) - 1, NS).astype(int)]
    M = []
    for b in steps:
        a = b - 1
        ka, da = fs.get(a); kb, db = fs.get(b)
        iq, ir = ratio_matches(root_sift(db) @ root_sift(da).T, 0.8)
        M.append((np.column_stack([ka[ir], np.ones(len(ir))]) @ Ki.T, np.column_stack([kb[iq], np.ones(len(iq))]) @ Ki.T))
    for p in PITCHES:
     for WMIN in WMINS:
        n, ez, ex = basis(np.radians(p))
        rows = []
        for (xr, xq), b in zip(M, steps):
            a = b - 1
            fl = (xr @ n > WMIN) & (xq @ n > WMIN)
            raw = st.dtheta_rad[b] / cam.yaw_sign if np.isfinite(st.dtheta_rad[b]) else np.nan
            r = None
            if fl.sum() >= 6 and np.isfinite(raw):
                R, _ = cv2.Rodrigues(-raw * n)
                r = fit(xr[fl], xq[fl], R, n, ez, ex, THR / cam.focal_px)
            dp = v.pos_m[b] - v.pos_m[a]; h0 = v.heading_rad[a]
            fwd = np.cos(h0) * dp[0] + np.sin(h0) * dp[1]; left = -np.sin(h0) * dp[0] + np.cos(h0) * dp[1]
            Lprev = np.linalg.norm(v.pos_m[a] - v.pos_m[a - 1]) if a >= 1 else np.nan
            if r is None:
                rows.append((b, fwd, left, np.nan, np.nan, fl.sum(), 0, st.reason[b], Lprev)); continue
            (ua, ub), ninl = r
            C = -R.T @ (ua * ez + ub * ex)
            rows.append((b, fwd, left, C @ ez, cam.lateral_sign * (C @ ex), fl.sum(), ninl, st.reason[b], Lprev))
        res[(qid, p, WMIN)] = np.array(rows, float)
np.save('/tmp/scale11_probe4.npy', res, allow_pickle=True)
for p in PITCHES:
  for WMIN in WMINS:
    line = f'pitch {p:+d} wmin {WMIN}:'
    for q, o in ((2, 4), (4, 2)):
        C, T = res[(o, p, WMIN)], res[(q, p, WMIN)]
        ok = np.isfinite(C[:, 3]) & (C[:, 6] >= 8)
        L = np.hypot(C[ok, 1], C[ok, 2]); r = np.hypot(C[ok, 3], C[ok, 4])
        h = np.sum(L * r) / np.sum(r ** 2)
        okq = np.isfinite(T[:, 3]) & (T[:, 6] >= 8)
        Lq = np.hypot(T[okq, 1], T[okq, 2]); e = np.abs(h * np.hypot(T[okq, 3], T[okq, 4]) - Lq)
        line += f' | v{q}: h {h:.3f} valid {okq.mean():.2f} inl {np.median(T[:,6]):.0f} med {np.median(e):.3f} p95 {np.percentile(e,95):.3f} mean {e.mean():.3f}'
    print(line)
for q in (2, 4):
    T = res[(q, PITCHES[0], WMINS[0])]
    L = np.hypot(T[:, 1], T[:, 2]); e = np.abs(L - T[:, 8]); e = e[np.isfinite(e)]
    print(f'v{q} oracle previous labelled step: med {np.median(e):.3f} p95 {np.percentile(e,95):.3f} mean {e.mean():.3f}; labelled step med {np.median(L):.3f}, const 0.2 m: med {np.median(np.abs(L-np.median(L))):.3f} p95 {np.percentile(np.abs(L-np.median(L)),95):.3f}')
