# Probe of helper smspeed (2026-12-16): the PF's per-frame random draws, one call each against drawn in blocks of
# 64 frames (the same numbers of values): is block-drawn process noise worth it? (No: 1-4 us per frame.)
import timeit

import numpy as np

rng = np.random.default_rng(0)
for P in (300, 1000):
    a = min(timeit.repeat(lambda: (rng.standard_normal((P, 5)), rng.random(P), rng.standard_normal(P)), number=2000, repeat=5)) / 2000
    b = min(timeit.repeat(lambda: (rng.standard_normal((64, P, 5)), rng.random((64, P)), rng.standard_normal((64, P))),
                          number=50, repeat=5)) / 50 / 64
    print(P, "per frame: one call each %.1f us, drawn in blocks of 64 frames %.1f us" % (a * 1e6, b * 1e6))
