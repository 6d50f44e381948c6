# Probe of helper smspeed (2026-12-16), kept for the record of evaluation/results_tracker_speed.md: run at 2be4b2f; forces optimizer = lm and parses verbosityLM SUMMARY: why 91 of 152 LM tries are rejected. usage: lm_why.py SEQ.pkl
# SEQ.pkl: the speed sequence and its StoreContext, pickled as tracker_speed.py does (/tmp/smspeed/seq.pkl).
"""Why LM rejects steps: per optimize() call of the smoother (lm), the tries at the first iteration (the climb from
lambda 1e-5) and later (after an accepted step lambda drops 10x and the next try often fails)."""
import os, pickle, re, sys, tempfile
sys.path.insert(0, "/work/wt/smspeed")
from carttrack.trackers import make_tracker
from carttrack.trackers import smoother as sm
meas, ctx = pickle.load(open(sys.argv[1], "rb"))
orig = sm.optimizer_params
def lm_params(sc, ordering):
    cls, p = orig(type(sc)(**{**sc.__dict__, "optimizer": "lm"}), ordering)
    p.setVerbosityLM("SUMMARY")
    return cls, p
sm.optimizer_params = lm_params
tr = make_tracker("smoother", ctx)
sys.stdout.flush(); fd = os.dup(1); tmp = tempfile.TemporaryFile(mode="w+"); os.dup2(tmp.fileno(), 1)
try:
    t = tr.track(meas)
finally:
    os.dup2(fd, 1); os.close(fd)
tmp.seek(0)
calls, cur = [], None
for ln in tmp.read().splitlines():
    if ln.startswith("Initial error"):
        cur = []; calls.append(cur)
    m = re.match(r"\s*(\d+)\s+([-0-9.e+]+)\s+([-0-9.e+]+)\s+([-0-9.e+]+)\s+(\d)", ln)
    if m and cur is not None:
        cur.append((int(m.group(1)), float(m.group(3)), float(m.group(4))))
tot = rej = first_rej = 0
for c in calls:
    # a try is rejected when cost_change < 0 (gtsam prints the try; the next one with the same iter re-solves)
    r = [x for x in c if x[1] < 0]
    f = [x for x in c if x[0] == c[0][0] and x[1] < 0] if c else []
    lam_acc = [x[2] for x in c if x[1] >= 0]
    tot += len(c); rej += len(r); first_rej += len(f)
    print(f"call: tries {len(c)} rejected {len(r)} (at its first iteration {len(f)}); accepted at lambda "
          + " ".join(f"{v:.0e}" for v in lam_acc))
print(f"all: tries {tot}, rejected {rej}, of them at a call's first iteration (the climb from 1e-5) {first_rej}, start {t.extra['start']}")
