"""A/B of the CNN session layout end to end: `carttrack run 4 --no-verify --no-odometry` on
fresh copies of one prepared reference cache (the query's CNN features absent, so every run
computes them), variants alternating, N rounds.
Usage: python ab_layout_run.py PREP_CACHE N [VARIANTS] [--everything-on]
(PREP_CACHE: made by speed_benchmark.reference_cache for video 4, float32, smoother; with
``--everything-on`` the runs keep `run`'s defaults, verification and odometry, and PREP_CACHE must
be prepared with ``geometry=True``)."""
import filecmp
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

everything_on = "--everything-on" in sys.argv
argv = [a for a in sys.argv if a != "--everything-on"]
if len(argv) < 3:
    sys.exit("usage: python ab_layout_run.py PREP_CACHE N [VARIANTS] [--everything-on]")
prep = Path(argv[1])
code = {
    "default": "",
    "blocking": "import carttrack.inference as I; _m = I.make_session; "
                "I.make_session = lambda m, t, spinning=True: _m(m, t, False); ",
    "spinning": "import carttrack.inference as I; _m = I.make_session; "
                "I.make_session = lambda m, t, spinning=False: _m(m, t, True); ",
    "streams2": "from carttrack.features import EfficientNetLite0 as E; "
                "E.DEFAULT_LAYOUT = {**E.DEFAULT_LAYOUT, 'onnx': (8, 1, 2)}; ",
}
if len(argv) > 3:  # a comma list of the variants to run
    code = {k: code[k] for k in argv[3].split(",")}
outs = {}
for rnd in range(int(argv[2])):
    order = list(code) if rnd % 2 == 0 else list(code)[::-1]
    for tag in order:
        tmp = Path(tempfile.mkdtemp(prefix=f"abl_{tag}_", dir="/tmp"))
        cache = tmp / "cache"
        shutil.copytree(prep, cache, symlinks=True)
        out = tmp / "t.csv"
        args = ["run", "4", "--data", "/work/shared/egocart", "--tracker", "smoother", "--no-plot", "--no-progress",
                "--out", str(out), "--cache", str(cache)] + ([] if everything_on else ["--no-verify", "--no-odometry"])
        py = code[tag] + f"import sys; from carttrack.cli import main; sys.exit(main({args!r}))"
        la = os.getloadavg()[0]
        t0 = time.perf_counter()
        p = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-c", py], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode:
            print(p.stderr[-2000:])
            sys.exit(1)
        cpu = sum(float(x) for x in re.findall(r"(?:User|System) time \(seconds\): ([\d.]+)", p.stderr))
        rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1)) / 1024
        err = [ln for ln in p.stdout.splitlines() if "errors:" in ln]
        print(f"round {rnd} {tag}: wall {wall:.1f} s CPU {cpu:.1f} s maxRSS {rss:.0f} MB load@start {la:.2f} "
              f"{err[-1][:60] if err else ''}", flush=True)
        outs.setdefault(tag, []).append(out)
for tag in code:
    if tag != "default":
        same = filecmp.cmp(outs["default"][0], outs[tag][0], shallow=False)
        print(f"{tag}: {'identical CSV' if same else 'DIFFERENT CSV'} to default")
print("load at end", os.getloadavg())
