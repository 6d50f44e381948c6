import sys, numpy as np
a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
for k in a.files:
    if k in b.files:
        print(k, "identical" if np.array_equal(a[k], b[k]) else f"DIFF max {np.abs(a[k]-b[k]).max():.3e}")
