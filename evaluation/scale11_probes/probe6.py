"""Floor features by LK optical flow (Shi-Tomasi corners in the floor region of the earlier frame), derotated fit."""
import sys, time, numpy as np, cv2
sys.path.insert(0, __import__('os').path.dirname(__file__))
from floorfit import basis
from probe5lib import design, ransac_fit
from carttrack.data import load_dataset
from carttrack.cache import default_cache_dir
from carttrack.geometry.odometry import VisualOdometry
ds = load_dataset('/work/shared/egocart')
vo = VisualOdometry(cache_dir=default_cache_dir())
PITCHES = [float(x) for x in sys.argv[1].split(',')]; WMINS = [float(x) for x in sys.argv[2].split(',')]; THR = float(sys.argv[3]); NS = int(sys.argv[4]) if len(sys.argv) > 4 else 500
res = {}; tim = []
for qid in (2, 4):
    refs = [ds.video(i) for i in ds.labelled_ids if i != qid]
    v = ds.video(qid); cam = vo.camera(refs); K = cam.matrix; Ki = cam.inverse_matrix
    st = vo.steps(v, refs)
    dt = np.diff(v.t_s); cand = np.flatnonzero((dt > 0) & (dt < 1.5)) + 1
    steps = cand[np.linspace(0, len(cand) - 1, NS).astype(int)]
    for p in PITCHES:
      n, ez, ex = basis(np.radians(p))
      for WMIN in WMINS:
        y0 = int(np.ceil(cam.principal_px[1] + cam.focal_px * np.tan(np.arcsin(WMIN) - np.radians(p))))  # rough row
        mask = np.zeros((144, 256), np.uint8); mask[max(0, y0):, :] = 255
        rows = []
        for b in steps:
            a = b - 1
            t0 = time.perf_counter()
            ga = cv2.imread(str(v.image_paths[a]), cv2.IMREAD_GRAYSCALE); gb = cv2.imread(str(v.image_paths[b]), cv2.IMREAD_GRAYSCALE)
            pts = cv2.goodFeaturesToTrack(ga, 150, 0.005, 5, mask=mask)
            raw = st.dtheta_rad[b] / cam.yaw_sign if np.isfinite(st.dtheta_rad[b]) else np.nan
            dp = v.pos_m[b] - v.pos_m[a]; h0 = v.heading_rad[a]
            fwd = np.cos(h0) * dp[0] + np.sin(h0) * dp[1]; left = -np.sin(h0) * dp[0] + np.cos(h0) * dp[1]
            r = None; nf = 0
            if pts is not None and len(pts) >= 6 and np.isfinite(raw):
                R, _ = cv2.Rodrigues(-raw * n)
                Hinf = K @ R @ Ki
                pred = cv2.perspectiveTransform(pts.astype(np.float32), Hinf)
                q, s1, _ = cv2.calcOpticalFlowPyrLK(ga, gb, pts, pred.copy(), winSize=(15, 15), maxLevel=3, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
                back, s2, _ = cv2.calcOpticalFlowPyrLK(gb, ga, q, pts.copy(), winSize=(15, 15), maxLevel=3, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
                good = (s1.ravel() == 1) & (s2.ravel() == 1) & (np.linalg.norm((back - pts).reshape(-1, 2), axis=1) < 0.5)
                xr = np.column_stack([pts.reshape(-1, 2)[good], np.ones(good.sum())]) @ Ki.T
                xq = np.column_stack([q.reshape(-1, 2)[good], np.ones(good.sum())]) @ Ki.T
                fl = (xr @ n > WMIN) & (xq @ n > WMIN); nf = int(fl.sum())
                if nf >= 6:
                    A, bb, pz = design(xr[fl], xq[fl], R, n)
                    r = ransac_fit(A, bb, pz, THR / cam.focal_px, np.column_stack([ez, ex]))
            tim.append(time.perf_counter() - t0)
            if r is None:
                rows.append((b, fwd, left, np.nan, np.nan, nf, 0, st.reason[b])); continue
            u, ninl = r; C = -R.T @ u
            rows.append((b, fwd, left, C @ ez, cam.lateral_sign * (C @ ex), nf, ninl, st.reason[b]))
        res[(qid, p, WMIN)] = np.array(rows, float)
np.save('/tmp/scale11_probe6.npy', res, allow_pickle=True)
print(f'time per step median {np.median(tim)*1e3:.2f} ms')
for key in sorted({k[1:] for k in res}):
    line = f'pitch {key[0]:+.1f} wmin {key[1]}:'
    for q, o in ((2, 4), (4, 2)):
        C, T = res[(o,) + key], res[(q,) + key]
        ok = np.isfinite(C[:, 3]) & (C[:, 6] >= 10)
        L = np.hypot(C[ok, 1], C[ok, 2]); r = np.hypot(C[ok, 3], C[ok, 4])
        h = np.sum(L * r) / np.sum(r ** 2)
        okq = np.isfinite(T[:, 3]) & (T[:, 6] >= 10)
        Lq = np.hypot(T[okq, 1], T[okq, 2]); e = np.abs(h * np.hypot(T[okq, 3], T[okq, 4]) - Lq)
        ef = np.abs(h * T[okq, 3] - T[okq, 1]); el = np.abs(h * T[okq, 4] - T[okq, 2])
        line += f' | v{q}: h {h:.3f} valid {okq.mean():.2f} inl {np.median(T[:,6]):.0f} med {np.median(e):.3f} p95 {np.percentile(e,95):.3f} mean {e.mean():.3f} (fwd p95 {np.percentile(ef,95):.3f} lat p95 {np.percentile(el,95):.3f})'
    print(line)
