#!/bin/bash
# paired A/B: old (93f12dd) vs new (HEAD snapshot) run 4 with everything on, each on a fresh copy of
# a reference cache that its own code prepared; alternating rounds
cd /tmp
for r in 1 2 3; do
  for arm in old new; do
    if [ $arm = old ]; then code=/tmp/s13/base; src=/tmp/s13/ref_nogeo_old; else code=/tmp/s13/final; src=/tmp/s13/ref_nogeo2; fi
    rm -rf /tmp/s13/ab_$arm && cp -a $src /tmp/s13/ab_$arm
    l=$(cut -d' ' -f1 /proc/loadavg)
    PYTHONPATH=$code /usr/bin/time -f "%e %U %S %M" -o /tmp/s13/ab_time python -c "import sys; from carttrack.cli import main; sys.exit(main())" run 4 --data /work/shared/egocart --tracker smoother --no-plot --no-progress --no-verify --no-odometry --cache /tmp/s13/ab_$arm --out /tmp/s13/ab_$arm/t.csv > /tmp/s13/ab_$arm.out 2>&1
    echo "round $r $arm load $l: $(cat /tmp/s13/ab_time) $(md5sum < /tmp/s13/ab_$arm/t.csv | cut -c1-12) $(grep errors /tmp/s13/ab_$arm.out | cut -c1-60)"
  done
done
