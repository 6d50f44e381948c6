"""cProfile of one stage inside one `carttrack run`: MODULE:ATTR (a function or Class.method
looked up where run calls it), e.g. carttrack.run:store_context.
usage: python fnprof.py MODULE:ATTR CACHE_DIR VIDEO [run options...]"""
import cProfile
import functools
import importlib
import pstats
import sys

from carttrack import cli

target, cache, video, *rest = sys.argv[1:]
mod_name, attr = target.split(":")
owner = importlib.import_module(mod_name)
parts = attr.split(".")
for p in parts[:-1]:
    owner = getattr(owner, p)
orig = getattr(owner, parts[-1])


@functools.wraps(orig)
def wrapped(*a, **kw):
    pr = cProfile.Profile()
    pr.enable()
    try:
        return orig(*a, **kw)
    finally:
        pr.disable()
        pstats.Stats(pr).sort_stats("cumulative").print_stats(40)


setattr(owner, parts[-1], wrapped)
sys.exit(cli.main(["run", video, "--cache", cache, "--no-plot", "--no-progress", "--out", cache + "/t.csv"] + rest))
