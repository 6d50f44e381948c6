#!/bin/sh
# the pools and the trackers, after chain.sh (nothing trains here); explicit options, so a change of defaults
# after the runs cannot change what is read
cd /work/wt/svr19 && . .venv/bin/activate
L='{"c_grid": [1, 10, 100], "gamma_grid": [0.125, 0.5, 2, 8], "grid_samples": 1500, "select": "cv"}'
N='{"c_grid": [0.3, 1, 3, 10, 30, 100, 300], "gamma_grid": [0.125, 0.25, 0.5, 1, 2, 4, 8], "grid_samples": 3000, "select": "validation"}'
(echo "== pools"; uptime; date) >> /tmp/svr19/after.log
python evaluation/pool_cached_folds.py --data /work/shared/egocart --localizers svr-posenet,svr-triplet --group 0,1,2,4,6 "$N" --out evaluation/results_svr_selection_pooled_benchmark.md >> /tmp/svr19/after.log 2>&1
python evaluation/pool_cached_folds.py --data /work/shared/egocart --localizers svr-posenet,svr-triplet --group 0,1,2,4,6 "$L" --no-feature-timing --out evaluation/results_svr_selection_legacy_pooled_benchmark.md >> /tmp/svr19/after.log 2>&1
NO="--option c_grid=[0.3,1,3,10,30,100,300] --option gamma_grid=[0.125,0.25,0.5,1,2,4,8] --option grid_samples=3000 --option select=\"validation\""
LO="--option c_grid=[1,10,100] --option gamma_grid=[0.125,0.5,2,8] --option grid_samples=1500 --option select=\"cv\""
for loc in svr-posenet svr-triplet; do
  (echo "== trackers $loc new"; uptime; date) >> /tmp/svr19/after.log
  python evaluation/regression_tracker_check.py --data /work/shared/egocart --localizer $loc --videos 0,1,2,4,6 $NO --covs mcd --trackers smoother,pf --odometry --out /tmp/svr19/trk_${loc}_new.json >> /tmp/svr19/after.log 2>&1
done
(echo "== trackers svr-triplet legacy"; uptime; date) >> /tmp/svr19/after.log
python evaluation/regression_tracker_check.py --data /work/shared/egocart --localizer svr-triplet --videos 0,1,2,4,6 $LO --covs mcd --trackers smoother,pf --odometry --out /tmp/svr19/trk_svr-triplet_legacy.json >> /tmp/svr19/after.log 2>&1
(echo "== done"; uptime; date) >> /tmp/svr19/after.log
