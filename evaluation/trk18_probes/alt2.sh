#!/bin/bash
# alternating smoother runs of main (/tmp/trk18_base) and the final branch code (/tmp/trk18_cur2) per video pickle; $1 repeats
. /work/wt/trk18/.venv/bin/activate
export OMP_NUM_THREADS=1 PYTHONPATH=
uptime
for r in $(seq 1 $1); do
  for v in 4 0 2; do
    for tag in base cur2; do
      echo "== $tag v$v rep $r"; SEQ=/tmp/trk18/v$v.pkl nice -n 10 python /tmp/trk18/quick.py /tmp/trk18_$tag smoother /tmp/trk18/runs/v${v}_$tag.npz 1
    done
  done
done
uptime
for v in 4 0 2; do python /tmp/trk18/cmp.py /tmp/trk18/runs/v${v}_base.npz /tmp/trk18/runs/v${v}_cur2.npz; done
