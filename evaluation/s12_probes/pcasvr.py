"""Screen (fold dump of features.py / trip_ft.py): SVR validation-video error on PCA-reduced features. Usage: python pcasvr.py DUMP.npz K,K,.. (0: no PCA)"""
import sys, numpy as np
from sklearn.decomposition import PCA
from sklearn.metrics.pairwise import rbf_kernel
from sklearn.svm import SVR
z=np.load(sys.argv[1])
X,Y,Xv,Yv=z['Xtr'].astype(np.float64),z['Ytr'],z['Xval'].astype(np.float64),z['Yval']
rng=np.random.default_rng(0)
idx=np.sort(rng.choice(len(X),3000,replace=False)); X3,Y3=X[idx],Y[idx]
mu,sd=Y3.mean(0),Y3.std(0)+1e-9; Z=(Y3-mu)/sd
for k in [int(a) for a in sys.argv[2].split(',')]:
    if k>0:
        p=PCA(k,random_state=0).fit(X3); A,Av=p.transform(X3),p.transform(Xv)
    else: A,Av=X3,Xv
    sub=A[rng.choice(len(A),1000,replace=False)]
    d=((sub[:,None]-sub[None])**2).sum(-1); g0=1/np.median(d[np.triu_indices(len(sub),1)])
    for g in [0.5,1,2,4]:
        K=rbf_kernel(A,A,gamma=g*g0); Kv=rbf_kernel(Av,A,gamma=g*g0)
        for C in [100]:
            pred=np.empty((len(Av),4))
            for j in range(4):
                eps=(0.1 if j<2 else 0.05)/sd[j]
                pred[:,j]=SVR(kernel='precomputed',C=C,epsilon=eps,cache_size=500).fit(K,Z[:,j]).predict(Kv)
            P=pred*sd+mu
            pe=np.linalg.norm(P[:,:2]-Yv[:,:2],axis=1).mean()
            print(f'k={k} g={g} C={C}: pe {pe:.2f} m',flush=True)
