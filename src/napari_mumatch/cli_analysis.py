"""``mumatch analyze``, ``morph``, ``internal`` and ``consistency``: shape analysis from the command line.

Thin wrappers around :mod:`.engine.analysis`; :func:`register` adds the
subcommands to the parser built in :mod:`.cli` (same conventions: progress bars on
stderr, ``--quiet``, ``--force``, one-line errors with exit status 2).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


class _Bars:
    """One progress bar per stage (``progress(stage, done, total)`` of the engine workflows)."""

    def __init__(self, quiet: bool):
        self.quiet, self.stage, self.bar, self.done = quiet, None, None, 0

    def __call__(self, stage: str, done: int, total: int):
        from .cli import Progress

        if stage != self.stage:
            self.close()
            self.stage, self.done = stage, 0
            self.bar = Progress(total, stage, self.quiet, unit="step")
        self.bar.update(done - self.done)
        self.done = done

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _note(msg: str):
    print(f"mumatch: note: {msg}", file=sys.stderr)


def _run(args, fn, *a, **kw):
    bars = _Bars(args.quiet)
    try:
        return fn(*a, progress=bars, **kw)
    finally:
        bars.close()


def _groups_args(args):
    return {"groups": args.groups, "pattern": args.group_pattern}


def cmd_analyze(args):
    """Match a folder of meshes to a reference and write the shape analysis (see docs/analysis.md)."""
    from .cli import _config, say
    from .engine.analysis import analyze_folder

    t0 = time.perf_counter()
    stats = _run(args, analyze_folder, args.folder, args.reference, args.output, _config(args),
                 n_permutations=args.permutations, seed=args.seed, n_modes=args.modes, mode_sd=args.mode_sd,
                 force=args.force, distortion=args.distortion, reuse=args.matches or (), rematch=args.rematch,
                 warn=_note, **_groups_args(args))
    how = list(stats["matches"].values())
    checked = f", {how.count('checked')} checked by 'mumatch consistency'" if "checked" in how else ""
    say(args, f"analysed {stats['n_specimens']} specimens ({how.count('reused')} matches reused{checked}, "
              f"{how.count('computed')} computed) in {time.perf_counter() - t0:.1f} s -> {args.output}")
    a = stats.get("procrustes_anova")
    if a:
        say(args, f"  Procrustes ANOVA: F = {a['F']:.3g}, R2 = {a['R2']:.3f}, p = {a['p_value']:.3g} "
                  f"({a['permutations']} permutations)")
    for name, msg in stats["failures"].items():
        print(f"  left out {name}: {msg}", file=sys.stderr)
    say(args, f"  report: {Path(args.output) / 'report.md'}")
    return 0


def cmd_morph(args):
    """Match SOURCE to TARGET and write the as-isometric-as-possible morph as OUT/step_000.ply ..."""
    from .cli import _config, say
    from .engine.analysis import morph_files

    t0 = time.perf_counter()
    r = _run(args, morph_files, args.source, args.target, args.output, args.steps, _config(args), force=args.force,
             gif=args.gif, warn=_note)
    say(args, f"{r['steps'] + 1} frames of {r['n_vertices']} vertices in {time.perf_counter() - t0:.1f} s -> "
              f"{args.output} (match distortion {r['distortion']:.4f}"
              f"{', mirror image' if r['reflected'] else ''})" + (f"; {r['gif']}" if r.get("gif") else ""))
    return 0


def cmd_internal(args):
    """Analyse internal surfaces carried by their containers' correspondences (paper 4.2)."""
    from .cli import _config, say
    from .engine.analysis import analyze_internal

    t0 = time.perf_counter()
    stats = _run(args, analyze_internal, args.containers, args.internals, args.reference, args.output,
                 _config(args), n_control=args.control_points, n_permutations=args.permutations, seed=args.seed,
                 icp=not args.no_icp, force=args.force, reuse=args.matches or (), warn=_note, **_groups_args(args))
    say(args, f"analysed {stats['n_specimens']} internal surfaces in {time.perf_counter() - t0:.1f} s -> {args.output}")
    a = stats.get("procrustes_anova")
    if a:
        say(args, f"  Procrustes ANOVA: F = {a['F']:.3g}, R2 = {a['R2']:.3f}, p = {a['p_value']:.3g}")
    if stats["without_internal"]:
        print(f"  no internal surface (left out): {', '.join(stats['without_internal'])}", file=sys.stderr)
    for name, msg in stats["failures"].items():
        print(f"  left out {name}: {msg}", file=sys.stderr)
    return 0


def cmd_consistency(args):
    """Check the maps of a finished 'mumatch batch' against their compositions through other specimens."""
    from .cli import _config, say
    from .engine.workflows import consistency_of_batch

    t0 = time.perf_counter()
    cfg = _config(args)
    values = {k: v for k, v in (("intermediates", args.intermediates), ("gate", args.gate),
                                ("consensus", args.consensus)) if v is not None}
    if values:
        cfg = cfg.replace("consistency", **values)
    res = _run(args, lambda progress: consistency_of_batch(args.batch, args.output, cfg, force=args.force,
                                                           progress=lambda d, n: progress("checking maps", d, n)))
    dest = args.output or str(Path(args.batch) / "consistent")
    unchecked = sum(d != d for d in res.deviation.values())
    say(args, f"checked {len(res.maps) - unchecked} maps in {time.perf_counter() - t0:.1f} s, replaced "
        f"{len(res.replaced)} -> {dest}")
    beyond = [(s, t) for s, t in res.replaced if res.deviation[(s, t)] > cfg.consistency.gate]
    for s, t in beyond:
        say(args, f"  replaced {s} -> {t} (it lay {res.deviation[(s, t)]:.3f} sqrt(area) from its consensus)")
    if len(res.replaced) > len(beyond):
        say(args, f"  and {len(res.replaced) - len(beyond)} maps within the gate by a more central composition "
                  f"(report.csv lists them)")
    if res.refused:
        _note(f"{100 * res.disagreeing:.0f} % of the maps lie beyond the gate: too many for a consensus (symmetric "
              f"shapes matched to different symmetric solutions?); every map was kept as matched "
              f"(consistency.max_disagreeing {cfg.consistency.max_disagreeing}).")
    if unchecked:
        _note(f"{unchecked} of {len(res.maps)} maps had fewer than 2 specimens linked to both ends and were kept "
              f"as they are; match every pair ('mumatch batch DIR -o OUT --all-pairs') to check them all.")
    return 0


def _group_options(s):
    g = s.add_mutually_exclusive_group()
    g.add_argument("--groups", metavar="GROUPS.csv", help="CSV with columns specimen,group (file stems)")
    g.add_argument("--group-pattern", metavar="REGEX", help="groups from the names: a regular expression with one "
                   "(capturing group), e.g. '^(left|right)_'")
    s.add_argument("--permutations", type=int, default=999, metavar="P", help="permutations of the tests (default 999)")
    s.add_argument("--seed", type=int, default=0, help="random seed of the tests (default 0)")
    s.add_argument("--matches", action="append", metavar="BATCH_OUT", help="a 'mumatch batch' output folder to "
                   "reuse matches from, or a 'mumatch consistency' output folder: the maps it replaced, and the "
                   "others from the batch it checked (repeatable; DIR and OUT are always searched)")


def register(sub, common) -> None:
    """Add ``analyze``, ``morph``, ``internal`` and ``consistency`` to the subparsers ``sub`` (``common`` adds the shared options)."""
    import argparse

    s = sub.add_parser(
        "analyze", help="shape analysis of a folder: GPA, PCA, group tests, distortion matrix, report",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Match every mesh of DIR to the reference (reusing 'mumatch batch' results in DIR, OUT or\n"
        "--matches, and the maps replaced by 'mumatch consistency' when its folder is given as --matches),\n"
        "superimpose them by generalised Procrustes analysis and write to OUT: mean_shape.ply (scalar std),\n"
        "pca_scores.csv, pca_modes/, distortion.csv/.png, stats.json, mean_difference.ply (with groups) and\n"
        "report.md. See docs/analysis.md.")
    s.add_argument("folder", metavar="DIR", help="folder of mesh files (names = file stems)")
    s.add_argument("--reference", required=True, metavar="NAME", help="the reference mesh (a file stem)")
    s.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder")
    _group_options(s)
    s.add_argument("--modes", type=int, default=5, metavar="K", help="PCA modes written (default 5)")
    s.add_argument("--mode-sd", type=float, default=2.0, metavar="SD",
                   help="mode shapes at -SD and +SD standard deviations (default 2)")
    s.add_argument("--distortion", choices=["auto", "all", "reference", "none"], default="auto",
                   help="distortion matrix: all = one match per pair, reference = maps composed through the "
                   "reference (no extra match), auto = all up to 30 specimens (default)")
    s.add_argument("--rematch", action="store_true", help="recompute the matches stored in OUT")
    s.add_argument("--vertices", type=int, metavar="N", help="resample every mesh to N vertices (default 2000)")
    common(s)
    s.set_defaults(func=cmd_analyze)

    s = sub.add_parser("morph", help="as-isometric-as-possible morph between two meshes, as a series of PLY files",
                       description=cmd_morph.__doc__ + " Rigid alignment without scaling; the frames have the "
                       "source's resampled connectivity.")
    s.add_argument("source", metavar="SOURCE", help="first mesh")
    s.add_argument("target", metavar="TARGET", help="last mesh")
    s.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder for step_000.ply ...")
    s.add_argument("--steps", type=int, default=20, metavar="T", help="time steps (T + 1 frames; default 20)")
    s.add_argument("--gif", metavar="OUT.gif", help="also write an animated GIF (needs imageio and matplotlib)")
    s.add_argument("--vertices", type=int, metavar="N", help="resample both meshes to N vertices (default 2000)")
    common(s)
    s.set_defaults(func=cmd_morph)

    s = sub.add_parser(
        "internal", help="internal structures carried by their containers' correspondences (paper 4.2)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="CONTAINER_DIR/<name>.* holds the containers, INTERNAL_DIR/<name>.* the surface inside each.\n"
        "Containers are matched to the reference; each internal surface is warped by a thin-plate spline on\n"
        "M container points (eq. 20), refined by ICP, corresponded by nearest neighbours to the reference's\n"
        "internal surface and placed in the containers' Procrustes frame. Writes OUT/mean_internal.ply (scalar\n"
        "std), stats.json, mean_difference.ply (with groups) and report.md.")
    s.add_argument("containers", metavar="CONTAINER_DIR", help="folder of container meshes")
    s.add_argument("internals", metavar="INTERNAL_DIR", help="folder of internal meshes (same file stems)")
    s.add_argument("--reference", required=True, metavar="NAME", help="the reference specimen (a file stem)")
    s.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder")
    s.add_argument("--control-points", type=int, default=200, metavar="M",
                   help="thin-plate spline control points on the container (default 200)")
    s.add_argument("--no-icp", action="store_true",
                   help="skip the ICP refinement onto the reference's internal surface")
    _group_options(s)
    s.add_argument("--vertices", type=int, metavar="N", help="resample the containers to N vertices (default 2000)")
    common(s)
    s.set_defaults(func=cmd_internal)

    s = sub.add_parser(
        "consistency", help="check the maps of a batch against each other; replace the ones that disagree",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Every map A -> B of the batch output BATCH_OUT is compared with its compositions A -> C -> B\n"
        "through the K specimens C best matched to both ends; a map further than GATE x sqrt(area) from the\n"
        "per-vertex consensus (medoid) of itself and those compositions is replaced by the composition that\n"
        "agrees best with the others (consistency.consensus: path), or by the per-vertex consensus (vertex);\n"
        "with path, a map within the gate is replaced by a composition clearly more central than itself.\n"
        "Writes OUT/<source>__<target>.csv for every pair (the batch's CSV format) and OUT/report.csv\n"
        "(source,target,deviation,replaced,intermediates), then OUT/consistency.json. Needs a batch of all\n"
        "pairs (--all-pairs) or a hub batch (--reference R --hubs K). 'mumatch analyze DIR -o A --reference R\n"
        "--matches OUT' then analyses the collection with the checked maps. See docs/batch.md.")
    s.add_argument("batch", metavar="BATCH_OUT", help="output folder of 'mumatch batch'")
    s.add_argument("-o", "--output", metavar="OUT", help="output folder (default BATCH_OUT/consistent)")
    s.add_argument("--intermediates", type=int, metavar="K",
                   help="compositions compared with each map (default consistency.intermediates, 8)")
    s.add_argument("--gate", type=float, metavar="GATE",
                   help="replace maps further than GATE x sqrt(area) from their consensus (default 0.05)")
    s.add_argument("--consensus", choices=["path", "vertex"],
                   help="what replaces a map: the composition that agrees best with the others (path, the "
                   "default) or each vertex's medoid image (vertex)")
    common(s)
    s.set_defaults(func=cmd_consistency)
