"""The ``mumatch`` command line: the engine, headless.

Each subcommand lives in a small function below; user errors (:class:`MumatchError`)
are printed as one line and exit with status 2, Ctrl-C exits with 130.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import __version__
from .cli_analysis import register as register_analysis
from .engine.errors import MumatchError


class Progress:
    """A tqdm bar on stderr, or nothing with ``--quiet``."""

    def __init__(self, total: int, desc: str, quiet: bool, unit: str = "it"):
        self.bar = None
        if not quiet:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True)

    def update(self, n: int = 1, postfix: str | None = None):
        if self.bar is not None:
            if postfix:
                self.bar.set_postfix_str(postfix, refresh=False)
            self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def say(args, *parts):
    if not getattr(args, "quiet", False):
        print(*parts, flush=True)


def _warn(args, message: str):
    """A one-line warning on stderr (above any progress bar), unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        from tqdm import tqdm

        tqdm.write(f"mumatch: warning: {message}", file=sys.stderr)


def _parse_labels(text: str | None):
    if not text:
        return None
    try:
        return [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise MumatchError(f"--labels must be comma-separated integers such as 1,2,5; got {text!r}.") from None


def _config(args):
    from .engine.config import load_config

    cfg = load_config(getattr(args, "config", None))
    if getattr(args, "vertices", None) is not None:
        cfg = cfg.replace("resample", n_vertices=args.vertices)
    if getattr(args, "cache_dir", None):
        cfg = cfg.replace("cache", folder=str(args.cache_dir))
    if getattr(args, "no_cache", False):
        cfg = cfg.replace("cache", enabled=False)
    return cfg


# --- subcommands -------------------------------------------------------------------------------


def cmd_config(args):
    from .engine.config import dump_config

    if args.check:
        _config(args)
        say(args, f"{args.config}: valid")
        return 0
    sys.stdout.write(dump_config(_config(args)))
    return 0


def cmd_groom(args):
    from .engine.workflows import groom_to_folder

    cfg = _config(args)
    if args.smooth is not None:
        cfg = cfg.replace("groom", smooth=args.smooth)
    if args.no_clean:
        cfg = cfg.replace("groom", clean=False)
    t0 = time.perf_counter()
    bar = None

    def progress(done, total, label):
        nonlocal bar
        if bar is None:
            bar = Progress(total, "grooming", args.quiet, unit="label")
        bar.update(1, postfix=f"label {label}")

    try:
        table, written = groom_to_folder(
            args.labels_file, args.output, cfg, spacing=args.spacing, labels=_parse_labels(args.labels),
            resample_to=args.vertices, force=args.force, progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    ok = sum(1 for r in table if r["status"] == "ok")
    say(args, f"groomed {ok} of {len(table)} objects in {time.perf_counter() - t0:.1f} s -> {args.output}")
    for r in table:
        if r["status"] != "ok":
            say(args, f"  label {r['label']}: {r['status']}: {r['message']}")
    return 0 if ok else 1


def cmd_prepare(args):
    from .engine.atomic import check_writable
    from .engine.mesh_io import read_mesh, write_mesh
    from .engine.prepare import STAGES, prepare

    cfg = _config(args)
    out = Path(args.output)
    targets = [(Path(p), out / f"{Path(p).stem}.ply") for p in args.meshes]
    for _, dst in targets:
        check_writable(dst, args.force)
    bar = Progress(len(targets) * len(STAGES), "preparing", args.quiet, unit="stage")
    rows = []
    try:
        for src, dst in targets:
            t0 = time.perf_counter()
            mesh = read_mesh(src)
            prepared = prepare(mesh, cfg, progress=lambda s, n=src.stem: bar.update(1, postfix=f"{n}: {s}"),
                               warn=lambda m: _warn(args, m))
            if prepared.from_cache:
                bar.update(len(STAGES))
            write_mesh(dst, prepared.mesh)
            rows.append((src, prepared, time.perf_counter() - t0))
    finally:
        bar.close()
    for src, p, total in rows:
        if p.from_cache:
            say(args, f"{src.name}: {p.n_input_vertices} -> {p.n_vertices} vertices, from cache, {total:.2f} s")
        else:
            stages = ", ".join(f"{k} {v:.2f}" for k, v in p.timings.items())
            say(args, f"{src.name}: {p.n_input_vertices} -> {p.n_vertices} vertices, {total:.2f} s ({stages} s)")
    return 0


def cmd_match(args):
    from .engine.workflows import match_files

    cfg = _config(args)
    if args.pmf or args.no_pmf:
        cfg = cfg.replace("match", pmf=bool(args.pmf))
    if args.reflection:
        cfg = cfg.replace("match", reflection=args.reflection)
    descriptors = None
    if args.dfm:
        from .engine.dfm import load_for_config

        descriptors = load_for_config(args.dfm, cfg)
    t0 = time.perf_counter()

    def warn(msg):
        print(f"mumatch: warning: {msg}", file=sys.stderr)

    corr = match_files(args.source, args.target, args.output, cfg, force=args.force, descriptors=descriptors, warn=warn)
    refl = "mirror image (reflected)" if corr.reflected else "no reflection"
    say(args, f"{Path(args.source).name} -> {Path(args.target).name}: {len(corr.input_map)} rows -> {args.output} "
              f"in {time.perf_counter() - t0:.2f} s; {refl}; distortion {corr.distortion:.4f}"
              f"{'; bijective' if corr.bijective else ''}")
    return 0


def cmd_train(args):
    """Train deep functional maps (unsupervised) on a folder of meshes."""
    from .engine.atomic import check_writable
    from .engine.cache import Cache
    from .engine.mesh_io import READ_SUFFIXES, read_mesh
    from .engine.prepare import prepare

    try:
        from .engine.dfm import descriptor_settings
        from .engine.dfm_train import train
    except ImportError:
        raise MumatchError("training needs torch: pip install torch==2.13.0 (CPU), or the 'dfm' extra.") from None
    cfg = _config(args)
    if args.epochs is not None:
        cfg = cfg.replace("dfm", max_steps=args.epochs)
    if args.pairs:
        cfg = cfg.replace("dfm", pairs=args.pairs)
    if args.val is not None:
        cfg = cfg.replace("dfm", val_fraction=args.val)
    out = check_writable(args.output, args.force)
    paths = sorted(p for p in Path(args.folder).iterdir() if p.suffix.lower() in READ_SUFFIXES)
    if len(paths) < 2:
        raise MumatchError(f"{args.folder}: training needs at least two mesh files ({', '.join(READ_SUFFIXES)}).")
    cache = Cache(cfg.cache.folder or None, enabled=cfg.cache.enabled)
    bar = Progress(len(paths), "preparing", args.quiet, unit="mesh")
    meshes = []
    for p in paths:
        meshes.append(prepare(read_mesh(p), cfg, cache=cache))
        bar.update(1)
    bar.close()
    bar = Progress(cfg.dfm.max_steps, "training", args.quiet, unit="step")
    last = [0]

    def progress(info):
        bar.update(info["step"] - last[0], postfix=f"loss {info['loss']:.4f}" +
                   (f", val {info['best_val']:.4f}" if "best_val" in info else ""))
        last[0] = info["step"]

    try:
        result = train(meshes, cfg.dfm, descriptor_settings(cfg), progress=progress, save_path=out)
    finally:
        bar.close()
    say(args, f"trained on {len(meshes)} meshes in {result.seconds:.0f} s ({result.steps} steps, best validation "
              f"loss {result.best_val:.4f} at step {result.best_step}) -> {out}")
    return 0


def cmd_sample(args):
    from .engine.atomic import check_writable
    from .engine.samples import cell_volume, limb_bud_volume
    from .engine.volumes import write_volume_tiff

    out = check_writable(args.output, args.force)
    make = {"limb-buds": limb_bud_volume, "cells": cell_volume}[args.kind]
    labels, spacing, info = make(seed=args.seed)
    write_volume_tiff(out, labels, spacing)
    say(args, f"wrote {out}: {args.kind}, shape {labels.shape}, spacing (z, y, x) {tuple(spacing)}, {int(labels.max())} labels")
    return 0


def cmd_demo(args):
    """Generate the sample limb-bud volume, groom it and prepare every surface."""
    from .demo import run_demo

    return run_demo(args.output, force=args.force, quiet=args.quiet, vertices=args.vertices)


def cmd_batch(args):
    """Match many pairs of meshes on a dask cluster, resuming from OUT/manifest.json."""
    from .engine import batch, cluster
    from .engine.folder_lock import OutputLock

    if args.status:
        return _batch_status(args.status)
    modes = [m for m in (args.reference is not None, args.all_pairs, args.pairs is not None) if m]
    if args.folder is None or args.output is None or len(modes) != 1:
        raise MumatchError("batch needs DIR, -o OUT and exactly one of --reference NAME, --all-pairs, --pairs "
                           "PAIRS.csv (or --status OUT alone).")
    spec = (("reference", args.reference) if args.reference is not None else ("all", None) if args.all_pairs
            else ("csv", args.pairs))
    if args.hubs is not None and args.reference is None:
        raise MumatchError("--hubs K needs --reference NAME (the hubs are the specimens best matched to it).")
    if args.hubs is not None and args.hubs < 1:
        raise MumatchError(f"--hubs needs at least 1 hub, got {args.hubs}.")
    cfg = _config(args)
    if args.dfm and not Path(args.dfm).is_file():
        raise MumatchError(f"--dfm {args.dfm}: no such model file.")
    batch.pairs_for(args.folder, spec)  # bad pairs fail now, before a cluster starts
    bar = None
    failures = 0

    def progress(event, name, entry):
        nonlocal bar, failures
        if event == "start":  # twice with --hubs: the reference's pairs, then the hubs'
            if bar is not None:
                bar.close()
            bar = Progress(int(name), "pairs" if bar is None or args.hubs is None else "hub pairs", args.quiet,
                           unit="pair")
            return
        if event == "prepared":
            return
        failures += event == "failed"
        bar.update(1, postfix=f"{failures} failed" if failures else None)

    with OutputLock(args.output) as lock:  # before starting a cluster: a second run fails at once
        client = cluster.make_client(args.workers, args.scheduler)
        try:
            if args.dashboard:
                say(args, f"dask dashboard: {cluster.dashboard_address(client)}")
            if args.hubs is not None:
                from .engine.hubs import run_hub_batch

                result = run_hub_batch(args.folder, args.output, args.reference, args.hubs, cfg, client=client,
                                       model=args.dfm, force=args.force, progress=progress, lock=lock)
                say(args, f"hubs: {' '.join(result.manifest['pairs_mode'][1]['hubs'])}")
            else:
                result = batch.run_batch(args.folder, args.output, spec, cfg, client=client, model=args.dfm,
                                         force=args.force, progress=progress, lock=lock)
        finally:
            if bar is not None:
                bar.close()
            cluster.close_client(client)
    failed = [e for e in result.manifest["pairs"].values() if e["status"] == "failed"]
    for e in failed:
        print(f"  failed {e['source']} -> {e['target']}: {e['message']}", file=sys.stderr)
    say(args, result.summary())
    return 1 if failed else 0


def _batch_status(out):
    from .engine.batch import status_report

    print("\n".join(status_report(out)))
    return 0


# --- parser --------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mumatch",
        description="Landmark-free 3D shape correspondence of biological objects (muMatch).",
        epilog="Run 'mumatch COMMAND --help' for the options of a command.",
    )
    p.add_argument("--version", action="version", version=f"napari-mumatch {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def common(sp, config=True):
        sp.add_argument("--quiet", "-q", action="store_true", help="print nothing but errors")
        if config:
            sp.add_argument("--config", metavar="CFG.yml", help="YAML configuration (see 'mumatch config --dump')")
            sp.add_argument("--cache-dir", metavar="DIR", help="cache folder (default: $MUMATCH_CACHE_DIR or the user cache dir)")
            sp.add_argument("--no-cache", action="store_true", help="do not read or write the cache")
        sp.add_argument("--force", action="store_true", help="overwrite existing output files")

    s = sub.add_parser("demo", help="run the pipeline on built-in sample data", description=cmd_demo.__doc__)
    s.add_argument("-o", "--output", default="mumatch-demo", help="output folder (default: mumatch-demo)")
    s.add_argument("--vertices", type=int, default=2000, metavar="N", help="vertices per resampled surface (default 2000)")
    common(s, config=False)
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("sample", help="write a generated sample label volume (TIFF)",
                       description="Write a label volume generated in code, with its voxel spacing in the ImageJ metadata.")
    s.add_argument("kind", choices=["limb-buds", "cells"], help="which sample")
    s.add_argument("-o", "--output", required=True, metavar="OUT.tif", help="output TIFF file")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    common(s, config=False)
    s.set_defaults(func=cmd_sample)

    s = sub.add_parser("groom", help="label volume -> one surface mesh per object",
                       description="Turn a label volume (TIFF, .npy or zarr) into one cleaned surface per label, in physical "
                       "units and (z, y, x) order. Writes DIR/<stem>_label<id>.ply and DIR/objects.csv.")
    s.add_argument("labels_file", metavar="LABELS", help="label volume: .tif/.tiff, .npy or .zarr")
    s.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    s.add_argument("--spacing", type=float, nargs=3, metavar=("Z", "Y", "X"), help="voxel size (default: from the file, else 1 1 1)")
    s.add_argument("--labels", metavar="1,2,5", help="only these labels (default: all)")
    s.add_argument("--smooth", type=float, metavar="SIGMA", help="Gaussian smoothing of each mask in voxels (default 1.0)")
    s.add_argument("--vertices", type=int, metavar="N", help="also resample each surface to N vertices (default: keep marching cubes resolution)")
    s.add_argument("--no-clean", action="store_true", help="skip the pymeshfix repair")
    common(s)
    s.set_defaults(func=cmd_groom)

    s = sub.add_parser("prepare", help="resample meshes and precompute spectra, geodesics and descriptors (cached)",
                       description="Prepare meshes for matching: resample to N vertices, Laplace-Beltrami eigenpairs, "
                       "geodesic distances, HKS/WKS descriptors. Writes DIR/<stem>.ply (the resampled mesh) and fills the cache.")
    s.add_argument("meshes", nargs="+", metavar="MESH", help="mesh files (ply, obj, off, stl, vtk)")
    s.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    s.add_argument("--vertices", type=int, metavar="N", help="vertices after resampling (default 2000)")
    common(s)
    s.set_defaults(func=cmd_prepare)

    s = sub.add_parser(
        "match", help="dense correspondence between two meshes, as CSV",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Match SOURCE to TARGET (both prepared on the fly, cached) and write one CSV row per vertex of\n"
        "SOURCE as read from its file:\n\n"
        "  source_vertex      0-based index of the vertex in SOURCE's own vertex order\n"
        "  target_vertex      0-based index of its corresponding vertex in TARGET's own vertex order\n"
        "  source_x,y,z       the source vertex's coordinates, in SOURCE's frame and units\n"
        "  target_x,y,z       the target vertex's coordinates, in TARGET's frame and units\n\n"
        "The pipeline: functional map (eq. 5) with Laplacian and descriptor commutativity and the orientation\n"
        "term (the geodesic-kernel refinement of eqs. 6-11 is optional), rigid-alignment starts, ZoomOut,\n"
        "coupled (non-rigid ICP) refinement, optionally the product manifold filter (--pmf); mirror\n"
        "images are detected (--reflection auto) from the rigid fits and the maps' similarity fits of both hands.")
    s.add_argument("source", metavar="SOURCE", help="source mesh file")
    s.add_argument("target", metavar="TARGET", help="target mesh file")
    s.add_argument("-o", "--output", required=True, metavar="OUT.csv", help="output CSV (refused if it exists, unless --force)")
    s.add_argument("--vertices", type=int, metavar="N", help="resample both meshes to N vertices (default 2000)")
    pmf = s.add_mutually_exclusive_group()
    pmf.add_argument("--pmf", action="store_true",
                     help="apply the product manifold filter: a bijective map (~0.3 s more; less accurate on TEETH "
                          "and FAUST, so off by default)")
    pmf.add_argument("--no-pmf", action="store_true", help="skip the product manifold filter (the default; overrides "
                                                          "match.pmf: true in --config)")
    s.add_argument("--reflection", choices=["auto", "never", "always"], help="mirror-image handling (default auto)")
    s.add_argument("--dfm", metavar="MODEL.pt", help="a deep functional maps model from 'mumatch train'")
    common(s)
    s.set_defaults(func=cmd_match)

    s = sub.add_parser("train", help="train deep functional maps on a collection (unsupervised, torch)",
                       description=cmd_train.__doc__ + " Ctrl-C stops and keeps the best model so far.")
    s.add_argument("folder", metavar="DIR", help="folder of mesh files")
    s.add_argument("-o", "--output", required=True, metavar="MODEL.pt", help="model file to write")
    s.add_argument("--epochs", type=int, metavar="E", help="optimisation steps (default dfm.max_steps = 1000)")
    s.add_argument("--pairs", metavar="all|random:K", help="training pairs (default all)")
    s.add_argument("--val", type=float, metavar="FRACTION", help="fraction of meshes held out for validation (default 0.2)")
    s.add_argument("--vertices", type=int, metavar="N", help="vertices after resampling (default 2000)")
    common(s)
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("config", help="print or check the configuration",
                       description="Print the configuration as commented YAML (defaults, or a file's values merged in).")
    s.add_argument("--dump", action="store_true", help="print the configuration as commented YAML (the default action)")
    s.add_argument("--check", action="store_true", help="only check the --config file and say if it is valid")
    s.add_argument("--config", metavar="CFG.yml", help="a YAML configuration to merge over the defaults")
    s.add_argument("--quiet", "-q", action="store_true", help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_config)
    s = sub.add_parser(
        "batch", help="match many pairs of meshes on a dask cluster (resumable)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Match pairs of the meshes in DIR (names = file stems) and write OUT/pairs/<source>__<target>.csv\n"
        "(the 'mumatch match' format) and .npz, with OUT/manifest.json recording parameters, versions, input\n"
        "hashes and every pair's status. Rerunning the same command recomputes only pairs that are missing,\n"
        "failed or stale (an input or parameter changed). Prepared meshes are cached in config cache.folder,\n"
        "else OUT/cache. Exit status 1 if any pair failed. See docs/batch.md.")
    s.add_argument("folder", nargs="?", metavar="DIR", help="folder of mesh files (ply, obj, off, stl, vtk, vtp)")
    s.add_argument("-o", "--output", metavar="OUT", help="output folder")
    s.add_argument("--reference", metavar="NAME", help="match NAME (a file stem) to every other mesh")
    s.add_argument("--all-pairs", action="store_true", help="match every unordered pair once (source = first by name)")
    s.add_argument("--pairs", metavar="PAIRS.csv", help="CSV with columns source,target (file stems)")
    s.add_argument("--hubs", type=int, metavar="K", help="with --reference: then match the K specimens best matched "
                   "to the reference to every other mesh, so that 'mumatch consistency OUT' can check the reference's "
                   "maps (about (K + 1) n matches instead of n (n - 1) / 2)")
    s.add_argument("--workers", type=int, default=2, metavar="N", help="local worker processes (default 2)")
    s.add_argument("--scheduler", metavar="ADDRESS", help="use a running dask scheduler (e.g. tcp://host:8786) instead")
    s.add_argument("--dashboard", action="store_true", help="print the dask dashboard address (served if bokeh is "
                   "installed)")
    s.add_argument("--dfm", metavar="MODEL.pt", help="a deep functional maps model from 'mumatch train'")
    s.add_argument("--status", metavar="OUT", help="only print the done/running/failed/pending counts of OUT, "
                   "the run in progress and the failures")
    common(s)
    s.set_defaults(func=cmd_batch)
    register_analysis(sub, common)
    return p


def main(argv: list[str] | None = None, *, freeze_gc: bool = False) -> int:
    """Run the ``mumatch`` command line; returns the exit code.

    ``freeze_gc`` (the console script, :func:`run`): once the libraries are imported,
    their objects are moved out of the garbage collector's reach with :func:`gc.freeze`.
    The process ends with the command, so those objects are never garbage; without this,
    the collections during the run and the interpreter's final ones walk the whole heap
    of ~1000 imported modules: 0.3 s of a ~3 s ``mumatch match`` (docs/benchmarks.md).
    Callers that run :func:`main` inside a longer-lived process (tests, the napari
    widgets) leave it off.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    if getattr(args, "check", False) and not getattr(args, "config", None):
        parser.error("--check needs --config FILE")
    previous = _handle_sigterm()
    try:
        if args.func not in (cmd_config, cmd_sample):
            preload_extensions()
        if freeze_gc:
            import gc

            gc.freeze()  # also before the preparation's fork, as the gc docs advise for forked children
        return int(args.func(args) or 0)
    except MumatchError as exc:
        print(f"mumatch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print("mumatch: interrupted; finished outputs are kept, nothing half-written was left.", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        if previous is not None:
            import signal

            signal.signal(signal.SIGTERM, previous)
        if freeze_gc:
            import gc

            gc.freeze()  # what the command allocated is not collected at exit either


def run() -> None:
    """The ``mumatch`` console script and ``python -m napari_mumatch.cli``: :func:`main`, then exit."""
    sys.exit(main(freeze_gc=True))


EXTENSIONS = ("vtkmodules.vtkCommonCore", "pyvista", "pyacvd", "pymeshfix", "igl")


def preload_extensions(modules=EXTENSIONS):
    """Import the compiled libraries with SIGINT and SIGTERM deferred.

    A KeyboardInterrupt raised while VTK's extension modules initialise can crash the
    interpreter (seen once in 24 interrupted runs). While these imports run, the two
    signals are only recorded; once they are done the first one is raised as an ordinary
    Ctrl-C (or :class:`Terminated`). (Blocking the signals with ``pthread_sigmask`` is not
    enough: the kernel then delivers them to another thread, such as a BLAS worker, and
    Python still raises in the main thread.) Missing optional modules are skipped.
    """
    import importlib
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers can only be replaced from the main thread
    pending = []
    held = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in held}
    try:
        for name in modules:
            try:
                importlib.import_module(name)
            except ImportError:
                pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if pending:
        raise Terminated() if pending[0] == signal.SIGTERM else KeyboardInterrupt()


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill PID``, a batch system's time limit): unwound like Ctrl-C, exit 143."""


def _raise_terminated(signum, frame):
    raise Terminated()


def _handle_sigterm():
    """Treat SIGTERM like Ctrl-C, so atomic writes clean up; returns the previous handler."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None  # signal handlers can only be set from the main thread (main() called from a GUI worker)
    return signal.signal(signal.SIGTERM, _raise_terminated)


if __name__ == "__main__":  # pragma: no cover
    run()
