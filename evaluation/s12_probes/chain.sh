#!/bin/bash
# The regressors' per-frame covariance against the constant one, five folds, trackers with odometry.
cd "$(dirname "$0")/../.." && . .venv/bin/activate
OUT=${1:-/tmp/s12/chain}; mkdir -p "$OUT"
for L in posenet svr-posenet svr-triplet; do
  for S in constant nn-disagreement; do
    echo "== $L $S $(date -u +%H:%M:%S) load $(cut -d' ' -f1 /proc/loadavg)"
    python evaluation/regression_tracker_check.py --data /work/shared/egocart --localizer $L --videos 0,1,2,4,6 \
      --option "cov_scale=\"$S\"" --covs mcd --trackers smoother,pf --odometry --out "$OUT/trk_${L}_${S}.json" 2>&1 \
      | grep -v -i warn
  done
done
echo "== done $(date -u +%H:%M:%S)"
