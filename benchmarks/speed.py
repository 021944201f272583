"""Speed of one pair, side by side in one run: our warm pair (both prepared; defaults, with the
filter, and on one thread), our cold command (`mumatch match` in a fresh interpreter, nothing
cached; defaults and with --pmf), and pyFM's per-pair time (its README pipeline, preprocessing
included).

    python benchmarks/speed.py [--pairs 8] [--vertices 2000] [--no-pyfm]

TEETH pairs (the first within-family ones), ~5000-vertex .off files.

Before the cold commands, the package's modules are byte-compiled (``compileall``), as
``pip install`` does and as the first run of an editable install does on a normal machine.
Sandboxes that set ``PYTHONDONTWRITEBYTECODE`` never write those files, so every command
there would recompile the package's sources (about 0.3 s here); that is a property of the
sandbox, not of a cold command.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import machine, table
from correspondence import run_pyfm, teeth_pairs

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.match import match
from napari_mumatch.engine.mesh_io import read_mesh
from napari_mumatch.engine.prepare import prepare


def compile_package() -> None:
    """Byte-compile napari_mumatch's modules where they are installed (no-op when up to date)."""
    import compileall

    import napari_mumatch

    compileall.compile_dir(str(Path(napari_mumatch.__file__).parent), quiet=1)


def cold_command(a, b, vertices, tmp, *extra):
    out = Path(tmp) / "m.csv"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "napari_mumatch.cli", "match", str(a), str(b), "-o", str(out), "--force",
                    "--no-cache", "-q", "--vertices", str(vertices), *extra], check=True)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--vertices", type=int, default=2000)
    ap.add_argument("--no-pyfm", action="store_true")
    args = ap.parse_args()
    pairs, paths, _ = teeth_pairs()
    pairs = pairs[: args.pairs]
    cfg = Config().replace("resample", n_vertices=args.vertices)
    variants = {"warm (defaults)": cfg, "warm, with the filter (--pmf)": cfg.replace("match", pmf=True),
                "warm, one thread (as in batch workers)": cfg.replace("match", threads=1)}
    rows = {k: [] for k in (*variants, "cold command (defaults)", "cold command --pmf", "pyFM")}
    stages = []
    compile_package()
    with tempfile.TemporaryDirectory() as tmp:
        cache = Cache(Path(tmp) / "cache")
        for a, b, _ in pairs:
            pa = prepare(read_mesh(paths[a]), cfg, cache=cache)
            pb = prepare(read_mesh(paths[b]), cfg, cache=cache)
            for label, c in variants.items():
                t0 = time.perf_counter()
                corr = match(pa, pb, c)
                rows[label].append(time.perf_counter() - t0)
                if label.startswith("warm, with the filter"):
                    stages.append(corr.timings)
            rows["cold command (defaults)"].append(cold_command(paths[a], paths[b], args.vertices, tmp))
            rows["cold command --pmf"].append(cold_command(paths[a], paths[b], args.vertices, tmp, "--pmf"))
            if not args.no_pyfm:
                p2p, info = run_pyfm(paths[a], paths[b], None)
                rows["pyFM"].append(info["prep_s"] + info["match_s"])
            print(f"  {a}->{b}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in rows.items() if v), file=sys.stderr,
                  flush=True)
    print(f"machine: {machine()}\n")
    out = [{"what": k, "pairs": len(v), "median_s": float(np.median(v)), "min_s": float(np.min(v)),
            "max_s": float(np.max(v))} for k, v in rows.items() if v]
    print(table(out), "\n")
    keys = sorted({k for s in stages for k in s})
    print("Stages of the warm pair with the filter, CPU seconds summed over threads:")
    print(table([{"stage (warm pair)": k, "median_s": float(np.median([s.get(k, 0.0) for s in stages]))} for k in keys]))


if __name__ == "__main__":
    main()
