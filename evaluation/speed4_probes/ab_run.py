# probe of the speed4 reading (results_speed.md, 2026-12-16 14:05-15:00 UTC); paths as used then
"""A/B: `carttrack run 4 ...` of the baseline checkout and this one, alternating, each on a fresh copy
of one prepared reference cache; /usr/bin/time -v for wall, CPU, max RSS. Usage: ab_run.py plain|all ROUNDS"""
import os, re, shutil, subprocess, sys, tempfile, time, filecmp
from pathlib import Path
sys.path.insert(0, "/work/wt/speed4/evaluation")
import speed_benchmark as sb
from carttrack.data import load_dataset

mode, rounds = sys.argv[1], int(sys.argv[2])
geometry = mode == "all"
roots = {"base": Path("/tmp/speed4_base"), "new": Path("/work/wt/speed4")}
data = Path("/work/shared/egocart")
ds = load_dataset(data)
prep = Path(f"/tmp/speed4/refs_{mode}")
if not (prep / "READY").exists():
    shutil.rmtree(prep, ignore_errors=True); prep.mkdir(parents=True)
    t0 = time.perf_counter()
    sb.reference_cache(ds, Path.home() / ".cache/carttrack", 4, prep, geometry, "smoother")
    (prep / "READY").write_text("ok")
    print(f"prepared in {time.perf_counter() - t0:.1f} s", flush=True)
args = ["run", "4", "--data", str(data), "--tracker", "smoother", "--no-plot", "--no-progress"]
if not geometry:
    args += ["--no-verify", "--no-odometry"]
env = {**os.environ, "PYTHONPATH": ""}
outs = {}
for rnd in range(rounds):
    for tag, root in (list(roots.items()) if rnd % 2 == 0 else list(roots.items())[::-1]):
        tmp = Path(tempfile.mkdtemp(prefix=f"speed4_{tag}_", dir="/tmp/speed4"))
        cache = tmp / "cache"
        shutil.copytree(prep, cache, symlinks=True)
        out = tmp / "t.csv"
        cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "carttrack.cli", *args, "--out", str(out), "--cache", str(cache)]
        la = os.getloadavg()[0]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=root, env=env)
        wall = time.perf_counter() - t0
        if p.returncode:
            print(p.stderr[-3000:]); sys.exit(1)
        cpu = sum(float(x) for x in re.findall(r"(?:User|System) time \(seconds\): ([\d.]+)", p.stderr))
        rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1)) / 1024
        err = [l for l in p.stdout.splitlines() if "errors:" in l]
        print(f"round {rnd} {tag}: wall {wall:.1f} s  CPU {cpu:.1f} s  maxRSS {rss:.0f} MB  load@start {la:.2f}  {err[-1] if err else ''}", flush=True)
        outs.setdefault(tag, []).append(out)
        shutil.rmtree(cache)
for a in outs["new"]:
    for b in outs["base"]:
        print("identical CSV" if filecmp.cmp(a, b, shallow=False) else f"DIFFERENT CSV {a} {b}")
        break
    break
print("load at end", os.getloadavg())
