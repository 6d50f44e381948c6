import sys, time, numpy as np, cv2
from carttrack.data import load_dataset
from carttrack.cache import default_cache_dir
from carttrack.geometry.odometry import VisualOdometry
from carttrack.geometry.verification import root_sift, ratio_matches
ds = load_dataset('/work/shared/egocart')
vo = VisualOdometry(cache_dir=default_cache_dir())
YMIN = float(sys.argv[1]); THR = float(sys.argv[2])
out = {}
for qid, N in ((2, 400), (4, 400)):
    refs = [ds.video(i) for i in ds.labelled_ids if i != qid]
    v = ds.video(qid); cam = vo.camera(refs); K = cam.matrix
    st = vo.steps(v, refs)
    fs = vo.store.video_features(v)
    rows = []
    t0 = time.perf_counter()
    for b in range(1, N + 1):
        a = b - 1
        ka, da = fs.get(a); kb, db = fs.get(b)
        iq, ir = ratio_matches(root_sift(db) @ root_sift(da).T, 0.8)
        pa, pb = ka[ir].astype(np.float64), kb[iq].astype(np.float64)
        fl = (pa[:, 1] > YMIN) & (pb[:, 1] > YMIN)
        nf = int(fl.sum()); r = np.nan; nrm = (np.nan,)*3; ninl = 0
        if nf >= 8:
            H, m = cv2.findHomography(pa[fl], pb[fl], cv2.RANSAC, THR)
            if H is not None:
                ninl = int(m.sum())
                n_sol, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
                best = max(range(n_sol), key=lambda j: ns[j][1, 0])
                r = float(np.linalg.norm(ts[best])); nrm = tuple(ns[best].ravel())
        dp = v.pos_m[b] - v.pos_m[a]
        rows.append((b, np.linalg.norm(dp), r, nf, ninl, *nrm, st.kind[b], st.reason[b]))
    dtm = (time.perf_counter() - t0) / N
    out[qid] = np.array(rows, float)
    R = out[qid]
    print(f'video {qid}: {dtm*1e3:.1f} ms/step; floor matches median {np.median(R[:,3]):.0f}, inliers median {np.median(R[:,4]):.0f}; normal median {np.nanmedian(R[:,5:8],axis=0)}')
for q, o in ((2, 4), (4, 2)):
    C, T = out[o], out[q]
    ok = np.isfinite(C[:, 2]) & (C[:, 4] >= 15)
    h = np.sum(C[ok, 1] * C[ok, 2]) / np.sum(C[ok, 2] ** 2)
    hm = np.median(C[ok, 1][C[ok,1]>0.1] / C[ok, 2][C[ok,1]>0.1])
    okq = np.isfinite(T[:, 2]) & (T[:, 4] >= 15)
    e = np.abs(h * T[okq, 2] - T[okq, 1])
    print(f'test {q}: h(LS on {o}) {h:.3f} m (median ratio {hm:.3f}); valid {okq.mean():.2f}; |err| median {np.median(e):.3f} p95 {np.percentile(e,95):.3f} mean {e.mean():.3f}; labelled step median {np.median(T[:,1]):.3f}')
    mv = T[okq, 1] > 0.05
    print(f'   moving only: median {np.median(e[mv]):.3f} p95 {np.percentile(e[mv],95):.3f};  rel err median {np.median(e[mv]/T[okq,1][mv]):.3f}')
np.savez('/tmp/scale11_probe2.npz', **{str(k): v for k, v in out.items()})
