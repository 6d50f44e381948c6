# probe of the lead's reading (results_speed.md, 2026-12-16 15:58 UTC); paths as used then (PREP: a prepared reference cache without the query's CNN features)
import os, re, shutil, subprocess, sys, tempfile, time, filecmp
from pathlib import Path
prep = Path("/tmp/prep2")
code = {"default": "", "1thread": "from carttrack.features import EfficientNetLite0 as E; E.DEFAULT_LAYOUT = {**E.DEFAULT_LAYOUT, 'onnx': (8, 1, 1)}; "}
outs = {}
for rnd in range(int(sys.argv[1])):
    order = list(code) if rnd % 2 == 0 else list(code)[::-1]
    for tag in order:
        tmp = Path(tempfile.mkdtemp(prefix=f"abt_{tag}_", dir="/tmp"))
        cache = tmp / "cache"; shutil.copytree(prep, cache, symlinks=True)
        out = tmp / "t.csv"
        args = ["run", "4", "--data", "/work/shared/egocart", "--tracker", "smoother", "--no-plot", "--no-progress",
                "--no-verify", "--no-odometry", "--out", str(out), "--cache", str(cache)]
        py = code[tag] + f"import sys; from carttrack.cli import main; sys.exit(main({args!r}))"
        la = os.getloadavg()[0]; t0 = time.perf_counter()
        p = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-c", py], capture_output=True, text=True, cwd="/work/main")
        wall = time.perf_counter() - t0
        if p.returncode: print(p.stderr[-2000:]); sys.exit(1)
        cpu = sum(float(x) for x in re.findall(r"(?:User|System) time \(seconds\): ([\d.]+)", p.stderr))
        rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1)) / 1024
        err = [l for l in p.stdout.splitlines() if "errors:" in l]
        print(f"round {rnd} {tag}: wall {wall:.1f} s CPU {cpu:.1f} s maxRSS {rss:.0f} MB load@start {la:.2f} {err[-1][:60] if err else ''}", flush=True)
        outs.setdefault(tag, []).append(out)
print("identical CSV" if filecmp.cmp(outs["default"][0], outs["1thread"][0], shallow=False) else "DIFFERENT CSV")
print("load at end", os.getloadavg())
