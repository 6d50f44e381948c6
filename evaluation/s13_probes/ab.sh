#!/bin/bash
# Paired A/B of `carttrack run 4`: two checkouts alternating, each on a fresh copy of a reference cache its own
# code prepared (prep_code.py), ROUNDS rounds; prints wall s, user s, sys s, max RSS KB, the trajectory's md5.
# usage: ab.sh OLD_CODE OLD_CACHE NEW_CODE NEW_CACHE ROUNDS [run options...]
# session 13: ab.sh /tmp/s13/base /tmp/s13/ref_geo /tmp/s13/new /tmp/s13/ref_geo2 2            (everything on, 06:11)
#             ab.sh /tmp/s13/base /tmp/s13/ref_nogeo_old /tmp/s13/final /tmp/s13/ref_nogeo2 3 --no-verify --no-odometry
#             ab.sh /tmp/s13/base /tmp/s13/ref_geo /tmp/s13/final /tmp/s13/ref_geo_final 2    (everything on, 07:00)
old_code=$1; old_src=$2; new_code=$3; new_src=$4; rounds=$5; shift 5
cd /tmp
for r in $(seq 1 "$rounds"); do
  for arm in old new; do
    if [ $arm = old ]; then code=$old_code; src=$old_src; else code=$new_code; src=$new_src; fi
    rm -rf /tmp/s13/ab_$arm && cp -a "$src" /tmp/s13/ab_$arm
    l=$(cut -d' ' -f1 /proc/loadavg)
    PYTHONPATH=$code /usr/bin/time -f "%e %U %S %M" -o /tmp/s13/ab_time python -c "import sys; from carttrack.cli import main; sys.exit(main())" run 4 --data /work/shared/egocart --tracker smoother --no-plot --no-progress "$@" --cache /tmp/s13/ab_$arm --out /tmp/s13/ab_$arm/t.csv > /tmp/s13/ab_$arm.out 2>&1
    echo "round $r $arm load $l: $(cat /tmp/s13/ab_time) $(md5sum < /tmp/s13/ab_$arm/t.csv | cut -c1-12) $(grep errors /tmp/s13/ab_$arm.out | cut -c1-60)"
  done
done
