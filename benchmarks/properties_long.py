"""The property-based tests of tests/test_properties.py with the long hypothesis profile
(1000 random examples per test instead of CI's 30), one pytest run, with a table.

    python benchmarks/properties_long.py [--profile long] [-k EXPR]

CI runs the same tests with the bounded ``ci`` profile; this is the longer run the issue asks
for. Any failure prints hypothesis's minimal example.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from _common import machine, table

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="long")
    ap.add_argument("-k", default="", help="pytest -k expression to select tests")
    args = ap.parse_args()
    env = dict(os.environ, HYPOTHESIS_PROFILE=args.profile)
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--durations=0", "-rA",
           str(ROOT / "tests" / "test_properties.py")] + (["-k", args.k] if args.k else [])
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    rows = {}
    for line in proc.stdout.splitlines():
        m = re.match(r"\s*([\d.]+)s call\s+\S+::(\S+)", line)
        if m:
            rows.setdefault(m.group(2), {"test": m.group(2), "seconds": float(m.group(1)), "result": "?"})
        m = re.match(r"(PASSED|FAILED|ERROR) \S+::(\S+)", line)
        if m and m.group(2) in rows:
            rows[m.group(2)]["result"] = m.group(1).lower()
    print(f"machine: {machine()}\nprofile: {args.profile}; wall {wall:.0f} s; exit {proc.returncode}\n")
    print(table(sorted(rows.values(), key=lambda r: r["test"])))
    if proc.returncode:
        print(proc.stdout[-6000:])
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
