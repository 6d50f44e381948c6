import gtsam, numpy as np, time, threading
def make(n=5000):
    g = gtsam.NonlinearFactorGraph(); v = gtsam.Values()
    nm = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1,0.1,0.05]))
    rob = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(2.0), gtsam.noiseModel.Diagonal.Sigmas(np.array([0.5,0.5,0.2])))
    rng = np.random.default_rng(0)
    for i in range(n):
        v.insert(i, gtsam.Pose2(rng.normal()*3, rng.normal()*3, rng.normal()))
        g.add(gtsam.PriorFactorPose2(i, gtsam.Pose2(i*0.1, 0, 0), rob))
        if i: g.add(gtsam.BetweenFactorPose2(i-1, i, gtsam.Pose2(0.1,0,0), nm))
    return g, v
def opt(g, v):
    p = gtsam.LevenbergMarquardtParams(); p.setMaxIterations(10); p.setOrdering(gtsam.Ordering(list(range(5000))))
    return gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
a = make(); b = make()
t=time.perf_counter(); opt(*a); opt(*b); print("serial", time.perf_counter()-t)
t=time.perf_counter()
th=[threading.Thread(target=opt, args=x) for x in (a,b)]
[x.start() for x in th]; [x.join() for x in th]; print("threads", time.perf_counter()-t)
