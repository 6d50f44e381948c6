#!/bin/sh
# every fold's new default (both SVRs), then the old selection of svr-triplet on folds 2 and 4 (before rows)
cd /work/wt/svr19 && . .venv/bin/activate
for V in 1 0 2 4; do
  (echo "== fold $V"; uptime; date) >> /tmp/svr19/chain.log
  /usr/bin/time -v python evaluation/localizers_benchmark.py --data /work/shared/egocart --localizers svr-posenet,svr-triplet --videos $V --progress --out /tmp/svr19/bench_f$V.md >> /tmp/svr19/chain.log 2>&1
done
(echo "== legacy svr-triplet 2,4"; uptime; date) >> /tmp/svr19/chain.log
/usr/bin/time -v python evaluation/localizers_benchmark.py --data /work/shared/egocart --localizers svr-triplet --videos 2,4 --option 'c_grid=[1,10,100]' --option 'gamma_grid=[0.125,0.5,2,8]' --option grid_samples=1500 --option 'select="cv"' --progress --out /tmp/svr19/bench_legacy_t24.md >> /tmp/svr19/chain.log 2>&1
(echo "== done"; uptime; date) >> /tmp/svr19/chain.log
