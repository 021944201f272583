"""Output files of the shape analysis: meshes, tables, figures and the Markdown report.

Called by :mod:`.analysis`. Every file is written atomically. matplotlib is
optional: without it the PNG figures are skipped (one note through ``warn``) and
the report says so.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import atomic_path, write_text
from .errors import MumatchError
from .mesh import Mesh


def check_outputs(out: Path, names, force: bool) -> None:
    """Refuse to write into ``out`` when it already holds one of ``names``, unless ``force``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MumatchError(f"{out} exists and is not a folder; choose another output folder.")
    present = [n for n in names if (out / n).exists()]
    if present and not force:
        raise MumatchError(f"{out} already holds analysis results ({present[0]}); use --force to overwrite them, "
                           "or choose another output folder.")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path, data) -> Path:
    write_text(path, json.dumps(_jsonable(data), indent=1) + "\n")
    return Path(path)


def write_table(path, header, rows) -> Path:
    """A small CSV (numbers with 6 significant digits) written atomically."""
    def cell(v):
        return f"{v:.6g}" if isinstance(v, (float, np.floating)) else str(v)

    lines = [",".join(header)] + [",".join(cell(v) for v in r) for r in rows]
    write_text(path, "\n".join(lines) + "\n")
    return Path(path)


def _write_mesh(path, vertices, faces, **scalars) -> Path:
    from .mesh_io import write_mesh

    return write_mesh(path, Mesh(vertices, faces, {k: np.asarray(v, float) for k, v in scalars.items()},
                                 name=Path(path).stem))


# --------------------------------------------------------------------------- figures


def _pyplot(warn):
    try:
        import matplotlib
    except ImportError:
        if warn is not None:
            warn("matplotlib is not installed: the PNG figures are skipped (pip install matplotlib).")
        return None
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def render_surface(path, vertices, faces, values, title: str, label: str, symmetric: bool = False, plt=None):
    """PNG of a surface coloured by a per-vertex value, seen from two opposite sides (matplotlib ``plot_trisurf``)."""
    plt = plt or _pyplot(None)
    V = np.asarray(vertices, float) - np.mean(vertices, axis=0)
    _, _, Vt = np.linalg.svd(V, full_matrices=False)
    V = V @ Vt.T  # principal axes: the longest along x, the flattest along z (seen face on)
    face_values = np.asarray(values, float)[np.asarray(faces)].mean(axis=1)
    lim = float(np.nanmax(np.abs(face_values))) if symmetric else None
    vmin, vmax = (-lim, lim) if symmetric else (float(np.nanmin(face_values)), float(np.nanmax(face_values)))
    cmap = "RdBu_r" if symmetric else "viridis"
    fig = plt.figure(figsize=(8, 3.6))
    try:
        r = np.abs(V).max(axis=0) * 1.02
        for k, (elev, azim) in enumerate(((90, -90), (-90, -90))):
            ax = fig.add_subplot(1, 2, k + 1, projection="3d")
            surf = ax.plot_trisurf(V[:, 0], V[:, 1], V[:, 2], triangles=faces, linewidth=0, antialiased=False,
                                   cmap=cmap, shade=False)
            surf.set_array(face_values)
            surf.set_clim(vmin, vmax)
            ax.view_init(elev=elev, azim=azim)
            ax.set_xlim(-r[0], r[0]), ax.set_ylim(-r[1], r[1]), ax.set_zlim(-r[2], r[2])
            ax.set_box_aspect(tuple(r), zoom=1.1)
            ax.set_axis_off()
            ax.set_title("top" if k == 0 else "bottom", fontsize=9)
        fig.subplots_adjust(left=0.0, right=0.88, bottom=0.02, top=0.88, wspace=0.0)
        fig.colorbar(surf, cax=fig.add_axes([0.9, 0.15, 0.02, 0.65]), label=label)
        fig.suptitle(title, fontsize=10)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=90)
    finally:
        plt.close(fig)
    return Path(path)


def write_gif(path, frames, faces, warn=None, fps: int = 10):
    """Animated GIF of morph frames (imageio + matplotlib); None with a note when either is missing."""
    try:
        import imageio.v2 as imageio
    except ImportError:
        if warn is not None:
            warn("imageio is not installed: no GIF written (pip install imageio).")
        return None
    plt = _pyplot(warn)
    if plt is None:
        return None
    P = np.asarray(frames, float)
    c = P[0].mean(axis=0)
    r = np.abs(P - c).max()
    images = []
    for V in P - c:
        fig = plt.figure(figsize=(4, 4))
        ax = fig.add_subplot(projection="3d")
        ax.plot_trisurf(V[:, 0], V[:, 1], V[:, 2], triangles=faces, color="#c8a2c8", linewidth=0)
        ax.set_xlim(-r, r), ax.set_ylim(-r, r), ax.set_zlim(-r, r)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)
    with atomic_path(path) as tmp:
        imageio.mimsave(tmp, images, format="GIF", duration=1.0 / fps, loop=0)
    return str(path)


# --------------------------------------------------------------------------- the analysis outputs


def _difference_files(out, faces, mean, maps):
    files = {}
    for (a, b), m in maps.items():
        name = "mean_difference.ply" if len(maps) == 1 else f"mean_difference_{a}_vs_{b}.ply"
        files[(a, b)] = _write_mesh(out / name, mean, faces, displacement=m["displacement"],
                                    normal_displacement=m["normal_displacement"], p_value=m["p"], q_value=m["q"])
    return files


def write_analysis(out, faces, names, res, size, stats, maps, D, group_of, n_modes=5, mode_sd=2.0,
                   figures=True, warn=None) -> list[Path]:
    """Write every output of :func:`.analysis.analyze_folder` into ``out``."""
    from .statistics import mode_shape, pca_modes, plot_distortion

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mean = res.mean * size
    files = [_write_mesh(out / "mean_shape.ply", mean, faces, std=res.std_physical)]
    m = min(int(n_modes), len(names) - 1)
    pca = pca_modes(res.aligned, m) if m >= 1 else None
    group = [group_of[n] if group_of else "" for n in names]
    if pca is not None:
        files.append(write_table(out / "pca_scores.csv", ["specimen", "group"] + [f"PC{k + 1}" for k in range(m)],
                                 [[n, g, *s] for n, g, s in zip(names, group, pca.scores)]))
        (out / "pca_modes").mkdir(exist_ok=True)
        for k in range(m):
            for sign, tag in ((-1, "minus"), (1, "plus")):
                V = mode_shape(pca.mean, pca.modes, pca.stds, k, sign * mode_sd) * size
                files.append(_write_mesh(out / "pca_modes" / f"mode_{k + 1}_{tag}{mode_sd:g}sd.ply", V, faces,
                                         displacement=np.linalg.norm(V - pca.mean * size, axis=1)))
        cum = np.cumsum(pca.explained_variance_ratio)
        files.append(write_table(out / "pca_modes" / "explained_variance.csv",
                                 ["mode", "explained_variance_ratio", "cumulative", "sd"],
                                 [[k + 1, pca.explained_variance_ratio[k], cum[k], pca.stds[k]] for k in range(m)]))
        stats["pca"] = {"explained_variance_ratio": pca.explained_variance_ratio, "sd": pca.stds,
                        "mode_sd": float(mode_sd)}
    diff = _difference_files(out, faces, mean, maps)
    files += list(diff.values())
    if D is not None:
        files.append(write_table(out / "distortion.csv", ["specimen"] + list(names),
                                 [[n, *row] for n, row in zip(names, D)]))
    figs = {}
    plt = _pyplot(warn) if figures else None
    if plt is not None:
        figs["mean"] = render_surface(out / "mean_shape.png", mean, faces, res.std_physical,
                                      "mean shape, coloured by the per-vertex standard deviation", "std")
        for (a, b), mp in maps.items():
            figs[(a, b)] = render_surface(out / f"difference_{a}_vs_{b}.png", mean, faces, mp["normal_displacement"],
                                          f"mean {b} - mean {a}, along the outward normal", "displacement",
                                          symmetric=True)
        if D is not None and len(names) >= 2:
            figs["distortion"] = Path(plot_distortion(D, names, group if group_of else None, out / "distortion.png",
                                                      title="geodesic distortion after correspondence (eq. 19)"))
    files += list(figs.values())
    stats["figures"] = "written" if plt is not None else "skipped (matplotlib missing)" if figures else "disabled"
    files.append(write_json(out / "stats.json", stats))
    files.append(write_text_report(out / "report.md", stats, figs, diff, pca, D is not None))
    return files


def write_internal(out, faces, mean, std, stats, maps, figures=True, warn=None) -> list[Path]:
    """Outputs of :func:`.analysis.analyze_internal`: mean internal surface, difference maps, stats, report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [_write_mesh(out / "mean_internal.ply", mean, faces, std=std)]
    diff = _difference_files(out, faces, mean, maps)
    files += list(diff.values())
    figs = {}
    plt = _pyplot(warn) if figures else None
    if plt is not None:
        figs["mean"] = render_surface(out / "mean_internal.png", mean, faces, std,
                                      "mean internal surface, coloured by the per-vertex standard deviation", "std")
        for (a, b), mp in maps.items():
            figs[(a, b)] = render_surface(out / f"difference_{a}_vs_{b}.png", mean, faces, mp["normal_displacement"],
                                          f"mean {b} - mean {a}, along the outward normal", "displacement",
                                          symmetric=True)
    files += list(figs.values())
    files.append(write_json(out / "stats.json", stats))
    files.append(write_text_report(out / "report.md", stats, figs, diff, None, False, internal=True))
    return files


# --------------------------------------------------------------------------- report.md


def _p(p) -> str:
    return "n/a" if p is None else f"{p:.3g}"


def _verdict(p, alpha=0.05) -> str:
    return (f"significant at the 5 % level (p = {_p(p)})" if p < alpha
            else f"not significant at the 5 % level (p = {_p(p)})")


def write_text_report(path, stats, figs, diff, pca, has_distortion, internal=False) -> Path:
    """A Markdown report for a biologist: what was done, the numbers, the figures."""
    what = "internal structures" if internal else "shapes"
    L = [f"# Shape analysis of {stats['n_specimens']} {what}", ""]
    L += ["## What was done", ""]
    if internal:
        L += [f"Every container was matched to the reference container `{stats['reference']}`. Each internal "
              f"surface was carried into the reference container's frame by a thin-plate spline on "
              f"{stats['n_control']} container points, fitted to the reference internal surface by rigid ICP and "
              "corresponded to it by nearest neighbours. The internal surfaces were then placed in the frame of the "
              "containers' Procrustes alignment (so a structure that moves inside its container counts as a "
              "difference), and their mean, variation and group differences computed.", ""]
    else:
        L += [f"Every surface was resampled to {stats['n_vertices']} vertices and matched to the reference "
              f"`{stats['reference']}` (functional maps, ZoomOut and the product manifold filter), so that vertex "
              "*v* of every specimen is the same anatomical point. The specimens were then superimposed by "
              "generalised Procrustes analysis (translation, rotation and scaling to the same size removed; "
              "mirror images reflected), and the mean shape, the per-vertex variation, the principal modes "
              "of variation and the group differences computed on the aligned coordinates.", ""]
    groups = stats.get("groups")
    if groups:
        L += ["Groups: " + "; ".join(f"**{g}** ({len(v)}: {', '.join(v)})" for g, v in groups.items()) + ".", ""]
    if stats.get("failures"):
        L += ["Left out (could not be prepared or matched):", ""]
        L += [f"- `{n}`: {m}" for n, m in stats["failures"].items()] + [""]
    if not internal:
        L += ["## Specimens", "", "| specimen | group | centroid size | Procrustes distance to the mean | "
              "match distortion |", "|---|---|---|---|---|"]
        gof = {n: g for g, v in (groups or {}).items() for n in v}
        for n in stats["specimens"]:
            d = stats["match_distortion"].get(n)
            L.append(f"| {n} | {gof.get(n, '')} | {stats['centroid_sizes'][n]:.4g} | "
                     f"{stats['procrustes_distances'][n]:.4f} | {'reference' if d is None else f'{d:.4f}'} |")
        L += ["", "Centroid size: the square root of the summed squared distances of the vertices to their "
              "centroid (a size measure, in the meshes' units). Procrustes distance: the root-mean-square distance "
              "of a specimen's aligned vertices to the mean, in units of the mean's RMS radius. Match distortion: "
              "the mean change of geodesic distances under the map (eq. 19 of the muMatch paper; 0 for a perfect "
              "isometry); a specimen with a much larger value than the others may be badly matched.", ""]
    L += ["## Mean shape and variation", ""]
    mean_file = "mean_internal.ply" if internal else "mean_shape.ply"
    L += [f"`{mean_file}` holds the mean shape with a per-vertex scalar `std`: the root-mean-square distance "
          "of the specimens' corresponding points to the mean point, in the meshes' units.", ""]
    if "mean" in figs:
        L += [f"![mean shape coloured by std]({figs['mean'].name})", ""]
    if pca is not None:
        L += ["## Principal modes of variation", "", "| mode | variance explained | cumulative |", "|---|---|---|"]
        cum = np.cumsum(pca.explained_variance_ratio)
        L += [f"| PC{k + 1} | {r:.1%} | {c:.1%} |" for k, (r, c) in enumerate(zip(pca.explained_variance_ratio, cum))]
        L += ["", f"`pca_scores.csv` gives each specimen's score on every mode; `pca_modes/` holds the shapes at "
              f"-{stats['pca']['mode_sd']:g} and +{stats['pca']['mode_sd']:g} standard deviations along each mode "
              "(scalar `displacement`: the distance to the mean).", ""]
    L += ["## Group comparison", ""]
    a = stats.get("procrustes_anova")
    if a is None:
        L += [f"No group test: {stats.get('group_test', 'no groups')}.", ""]
    else:
        L += [f"Procrustes ANOVA (as geomorph's `procD.lm(coords ~ group)`): F = {a['F']:.3g}, "
              f"R² = {a['R2']:.3f} (the fraction of the shape variation explained by the groups), "
              f"p = {_p(a['p_value'])} from {a['permutations']} permutations of the group labels. The group effect "
              f"is {_verdict(a['p_value'])}. The smallest p a permutation test can give is "
              f"1/({a['permutations']} + 1).", ""]
        n_v = stats.get("n_vertices") or stats.get("n_internal_vertices")
        size = stats.get("mean_rms_radius") or stats.get("container_mean_rms_radius")
        L += ["| groups | Procrustes distance between means | RMS difference per vertex | p | p (BH-adjusted) | "
              "vertices with q < 0.05 | largest displacement |", "|---|---|---|---|---|---|---|"]
        for r in stats["pairwise"]:
            v = stats["vertexwise"].get(f"{r['a']} vs {r['b']}", {})
            L.append(f"| {r['a']} vs {r['b']} | {r['distance']:.4f} | {r['distance'] / np.sqrt(n_v) * size:.3g} | "
                     f"{_p(r['p_value'])} | {_p(r.get('p_adjusted'))} | {v.get('vertices_q_below_0.05', '')} | "
                     f"{v.get('max_displacement', float('nan')):.3g} |")
        L += ["", "Procrustes distance between means: the square root of the summed squared differences of the "
              "two mean shapes over all vertices, shapes scaled to unit RMS radius. RMS difference per vertex and "
              "largest displacement: in the meshes' units. For every vertex the "
              "difference of the two group means was also tested by permutation; q is the Benjamini-Hochberg "
              "false discovery rate. The difference meshes carry the scalars `displacement` (length of "
              "mean B - mean A, meshes' units), `normal_displacement` (its component along the outward normal: "
              "positive where B bulges out), `p_value` and `q_value`.", ""]
        for key, p in diff.items():
            L += [f"- `{p.name}`: {key[1]} relative to {key[0]}"]
            if key in figs:
                L += ["", f"  ![difference {key[0]} vs {key[1]}]({figs[key].name})", ""]
        L += [""]
    if has_distortion:
        mode = stats["distortion"]["mode"]
        L += ["## Distortion matrix", "", f"`distortion.csv`: the geodesic distortion (eq. 19) between every two "
              f"specimens after correspondence, {mode}. Similar shapes have small values; the heatmap orders the "
              "specimens by average-linkage clustering (dendrogram on top) and, with groups, shows the averages "
              "over group blocks (the paper's Figure 7B).", ""]
        if "distortion" in figs:
            L += [f"![distortion heatmap]({figs['distortion'].name})", ""]
    if stats.get("figures", "").startswith("skipped"):
        L += ["(Figures were not drawn: matplotlib is not installed.)", ""]
    L += ["## Files", "", "`stats.json` holds every number of this report (machine-readable).", ""]
    write_text(path, "\n".join(L))
    return Path(path)
