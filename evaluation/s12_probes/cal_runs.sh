#!/bin/bash
# `carttrack run V --localizer L` (default tracker and odometry) on every labelled video: the run's error and
# uncertainty lines, with the regressor's output covariance calibrated on its validation video.
cd "$(dirname "$0")/../.." && . .venv/bin/activate
for L in ${LOCS:-posenet svr-posenet svr-triplet}; do for V in 0 1 2 4 6; do
  echo "== $L video $V $(date -u +%H:%M:%S)"
  python -c "import sys; from carttrack.cli import main; sys.exit(main())" run $V --data /work/shared/egocart \
    --localizer $L --no-plot --no-progress --out /tmp/s12/cal_${L}_$V.csv 2>&1 | grep -E "^covariance calibration|^errors|^uncertainty"
done; done
