"""Synthetic sample data made in code: label volumes and meshes with known answers.

Nothing here downloads or reads a file. Every generator is deterministic for a
given ``seed``. The volumes are label images in (z, y, x) order with a voxel
``spacing`` in physical units; shapes are defined as implicit functions in
physical coordinates (negative inside) and sampled at voxel centres
``index * spacing``, the convention :mod:`.grooming` uses for mesh vertices.

- :func:`limb_bud_volume`: flattened limb-bud-like buds in two groups, "A" and
  "B"; group B carries a bump of known size at a known place in the bud's frame.
- :func:`cell_volume`: cell-like blobs (ellipsoids with mild smooth noise).
- :func:`ellipsoid_volume`: one ellipsoid, to compare with the analytic
  :func:`ellipsoid_area` and :func:`ellipsoid_volume_analytic`.
- :func:`sphere_mesh`, :func:`ellipsoid_mesh`, :func:`disc_mesh`: meshes built
  in numpy for other modules' tests.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation
from scipy.special import ellipeinc, ellipkinc

from .errors import VolumeError
from .mesh import Mesh

__all__ = [
    "limb_bud_volume",
    "cell_volume",
    "ellipsoid_volume",
    "ellipsoid_area",
    "ellipsoid_volume_analytic",
    "sphere_mesh",
    "ellipsoid_mesh",
    "disc_mesh",
    "bumpy_shape",
]


# --------------------------------------------------------------------------- analytic


def ellipsoid_volume_analytic(a: float, b: float, c: float) -> float:
    """Volume of an ellipsoid with semi-axes ``a, b, c``: 4/3 pi a b c."""
    return 4.0 / 3.0 * np.pi * a * b * c


def ellipsoid_area(a: float, b: float, c: float) -> float:
    """Exact surface area of an ellipsoid with semi-axes ``a, b, c``.

    Uses Legendre's form with incomplete elliptic integrals of the first and
    second kind (scipy's ``ellipkinc``/``ellipeinc``, parameter ``m = k**2``);
    for ``a >= b >= c``::

        phi = arccos(c / a),  m = a^2 (b^2 - c^2) / (b^2 (a^2 - c^2))
        S = 2 pi c^2 + 2 pi a b / sin(phi) * (E(phi, m) sin^2 phi + F(phi, m) cos^2 phi)

    Thomsen's approximation (error up to ~1 %) is not used: tests compare meshes
    with this value at the 2 % level.
    """
    a, b, c = sorted((float(a), float(b), float(c)), reverse=True)
    if min(a, b, c) <= 0:
        raise ValueError("semi-axes must be positive")
    if np.isclose(a, c, rtol=1e-12):
        return 4.0 * np.pi * a * a
    phi = np.arccos(c / a)
    m = a * a * (b * b - c * c) / (b * b * (a * a - c * c))
    s = np.sin(phi)
    return float(2 * np.pi * c * c + 2 * np.pi * a * b / s * (ellipeinc(phi, m) * s * s + ellipkinc(phi, m) * np.cos(phi) ** 2))


# --------------------------------------------------------------------------- meshes


def sphere_mesh(subdivisions: int = 3, radius: float = 1.0, name: str = "sphere") -> Mesh:
    """Icosphere: a closed, outward-oriented triangle mesh of a sphere.

    ``subdivisions`` loop subdivisions of an icosahedron give
    ``10 * 4**subdivisions + 2`` vertices (3 -> 642, 4 -> 2562, 5 -> 10242).
    """
    t = (1.0 + 5**0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(int(subdivisions)):
        v, f = _subdivide(v, f)
    return Mesh(v * radius, f, name=name)


def _subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split each triangle in four, projecting new midpoints onto the unit sphere."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e.sort(axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    mid = v[uniq[:, 0]] + v[uniq[:, 1]]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    m = len(f)
    idx = inv.reshape(3, m).T + len(v)  # midpoint index of edges (01, 12, 20)
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    ab, bc, ca = idx[:, 0], idx[:, 1], idx[:, 2]
    nf = np.concatenate([np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc], np.c_[ab, bc, ca]])
    return np.vstack([v, mid]), nf


def ellipsoid_mesh(semi_axes=(1.0, 0.7, 0.5), subdivisions: int = 3, name: str = "ellipsoid") -> Mesh:
    """Closed ellipsoid mesh: an icosphere scaled by ``semi_axes`` along its 3 axes."""
    m = sphere_mesh(subdivisions, 1.0, name=name)
    return Mesh(m.vertices * np.asarray(semi_axes, dtype=np.float64), m.faces, name=name)


def bumpy_shape(v: np.ndarray) -> np.ndarray:
    """An asymmetric shape from points ``v`` of the unit sphere: an ellipsoid with two bumps.

    No reflection or rotation maps it onto itself, so a map to a copy of it has one right
    answer (the examples use it as a "cell" with a known correspondence).
    """
    v = np.asarray(v, dtype=np.float64) * [1.5, 1.0, 0.7]
    for centre, height in (([1.0, 0.5, 0.3], 0.6), ([-0.6, -0.7, 0.2], 0.35)):
        c = np.asarray(centre) / np.linalg.norm(centre)
        u = v / np.linalg.norm(v, axis=1, keepdims=True)
        v = v * (1 + height * np.exp(-np.sum((u - c) ** 2, axis=1) / 0.15))[:, None]
    return v


def disc_mesh(n_rings: int = 12, radius: float = 1.0, height: float = 0.3, name: str = "disc") -> Mesh:
    """An open, curved disc: a dome ``z = height * (1 - r^2 / radius^2)`` over a disc.

    Points are laid on concentric rings (ring ``i`` has ``6 i`` points, so spacing
    is near-uniform) and triangulated by Delaunay in the plane; faces are
    oriented so normals point up (+z). The boundary is the outer ring.
    """
    pts = [np.zeros((1, 2))]
    for i in range(1, int(n_rings) + 1):
        ang = 2 * np.pi * np.arange(6 * i) / (6 * i)
        pts.append(i / n_rings * radius * np.c_[np.cos(ang), np.sin(ang)])
    xy = np.vstack(pts)
    f = Delaunay(xy).simplices.astype(np.int64)
    p = xy[f]
    cross = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
    f[cross < 0] = f[cross < 0][:, ::-1]
    f = f[np.abs(cross) > 1e-12 * radius * radius]
    z = height * (1.0 - (xy**2).sum(1) / radius**2)
    return Mesh(np.c_[xy, z], f, name=name)


# --------------------------------------------------------------------------- volumes


def _grid(shape, spacing, origin=(0.0, 0.0, 0.0)):
    """Physical coordinates (index * spacing) of a box of voxels, as broadcastable axes."""
    return [(o + np.arange(n)) * s for n, s, o in zip(shape, spacing, origin)]


def _paint(labels, spacing, centre, half, field, label):
    """Set ``label`` where ``field(points - centre) < 0`` in a box around ``centre``.

    Only the voxels within ``half`` (physical half-widths, per axis or one
    number) of ``centre`` are evaluated, so a volume with many objects costs
    about the sum of the objects' boxes.
    """
    spacing = np.asarray(spacing, dtype=np.float64)
    lo = np.maximum(np.floor((centre - half) / spacing).astype(int), 0)
    hi = np.minimum(np.ceil((centre + half) / spacing).astype(int) + 1, labels.shape)
    if np.any(hi <= lo):
        return
    z, y, x = np.meshgrid(*[np.arange(a, b) * s for a, b, s in zip(lo, hi, spacing)], indexing="ij")
    pts = np.stack([z.ravel(), y.ravel(), x.ravel()], axis=1) - centre
    inside = (field(pts) < 0).reshape(z.shape)
    box = labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    box[inside] = label


def _random_rotation(rng) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


def _place_on_grid(n, shape, spacing, radius, rng):
    """Centres for ``n`` non-overlapping spheres of ``radius``: one per cell of a grid, jittered.

    The box is split into the fewest cells (along its physical axes) that hold
    ``n`` objects; a centre moves at most so that its sphere stays in its cell,
    which rules out overlaps without rejection sampling.
    """
    extent = np.asarray(shape) * np.asarray(spacing)
    best = None
    for nz in range(1, n + 1):
        for ny in range(1, n + 1):
            nx = int(np.ceil(n / (nz * ny)))
            cell = extent / np.array([nz, ny, nx])
            score = cell.min()
            if best is None or score > best[0] + 1e-9:
                best = (score, (nz, ny, nx))
    dims = np.array(best[1])
    cell = extent / dims
    if np.any(cell < 2 * radius):
        raise VolumeError(
            f"{n} objects of radius {radius:.1f} do not fit in a {tuple(shape)} volume with spacing "
            f"{tuple(spacing)}; use fewer objects or a larger shape."
        )
    cells = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
    cells = cells[rng.permutation(len(cells))[:n]]
    slack = cell / 2 - radius
    return (cells + 0.5) * cell + rng.uniform(-1, 1, size=(n, 3)) * slack


def ellipsoid_volume(semi_axes=(10.0, 12.0, 16.0), spacing=(2.0, 0.5, 0.5), shape=None, centre=None,
                     rotation=None, margin: float = 4.0, label: int = 1):
    """A label volume holding one ellipsoid with physical ``semi_axes`` (z, y, x order).

    Parameters
    ----------
    semi_axes : 3 floats
        Semi-axes in physical units along the object's own axes.
    spacing : 3 floats
        Voxel size (z, y, x).
    shape : 3 ints, optional
        Volume shape; by default the ellipsoid plus ``margin`` voxels on each side.
    centre : 3 floats, optional
        Physical centre; by default the middle of the volume shifted by a third
        of a voxel, so the surface is not aligned with the grid.
    rotation : (3, 3) array, optional
        Object-to-world rotation (world = R @ object).

    Returns
    -------
    labels : (z, y, x) uint8 array
    spacing : tuple of 3 floats
    info : dict with ``semi_axes``, ``centre``, ``rotation``, ``area``, ``volume`` (analytic).
    """
    axes = np.asarray(semi_axes, dtype=np.float64)
    spacing = tuple(float(s) for s in spacing)
    sp = np.asarray(spacing)
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    if shape is None:
        shape = tuple(int(np.ceil(2 * axes.max() / s + 2 * margin)) + 1 for s in sp)
    shape = tuple(int(n) for n in shape)
    if centre is None:
        centre = (np.asarray(shape) - 1) / 2.0 * sp + sp / 3.0
    centre = np.asarray(centre, dtype=np.float64)
    labels = np.zeros(shape, dtype=np.uint8)

    def field(p):
        q = p @ rot  # world -> object frame (rows): q = R^T p
        return ((q / axes) ** 2).sum(1) - 1.0

    _paint(labels, sp, centre, axes.max() + sp.max(), field, label)
    info = {
        "semi_axes": tuple(axes), "centre": tuple(centre), "rotation": rot,
        "area": ellipsoid_area(*axes), "volume": ellipsoid_volume_analytic(*axes),
    }
    return labels, spacing, info


def _limb_bud_field(params):
    """Implicit function of a limb bud in its own frame (u proximal->distal, v width, w thickness).

    A flattened ellipsoid body joined smoothly (smooth minimum of the two
    fields, blending width ``k``) to a broader, flatter distal paddle, plus an
    optional Gaussian bump pushing the surface out near ``bump_centre``.
    """
    body = np.asarray(params["body_axes"])
    paddle = np.asarray(params["paddle_axes"])
    p_off = np.array([params["paddle_offset"], 0.0, 0.0])
    k = 0.35
    bump = params.get("bump")

    def field(q):
        # Distance-like fields: |q / axes| - 1 scaled by the smallest axis so both
        # parts are in comparable (physical) units before blending.
        f1 = (np.sqrt(((q / body) ** 2).sum(1)) - 1.0) * body.min()
        f2 = (np.sqrt((((q - p_off) / paddle) ** 2).sum(1)) - 1.0) * paddle.min()
        h = np.clip(0.5 + 0.5 * (f2 - f1) / (k * body.min()), 0.0, 1.0)
        f = f2 * (1 - h) + f1 * h - k * body.min() * h * (1 - h)
        if bump is not None:
            d2 = ((q - np.asarray(bump["centre"])) ** 2).sum(1)
            f = f - bump["height"] * np.exp(-d2 / (2 * bump["radius"] ** 2))
        return f

    return field


def limb_bud_volume(n_objects: int = 8, shape=(48, 192, 192), spacing=(2.0, 0.5, 0.5), seed: int = 0):
    """Limb-bud-like closed shapes in two groups with a known shape difference.

    Each bud is a flattened body (semi-axes ~ 13 x 9 x 5.5 physical units along
    its proximal-distal, width and thickness axes) with a broader, flatter
    distal paddle, with a few percent of random size variation, placed at a
    random position and orientation without overlaps. Group "B" buds carry
    a Gaussian bump on the dorsal (+w) side of the paddle, of height 3 and
    radius 3 (physical units; it moves the surface out by about 2.4), at a
    fixed place in the bud's own frame.

    Returns
    -------
    labels : (z, y, x) uint8 array, labels 1..n_objects
    spacing : tuple of 3 floats (anisotropic by default: z coarser)
    info : dict label -> {"group", "rotation" (object->world, world = R @ q + centre),
        "centre" (physical z, y, x), "params" (shape parameters), "bump"
        (None for group A; for B: "centre" in the object frame, "centre_world",
        "radius", "height")}.
    """
    rng = np.random.default_rng(seed)
    spacing = tuple(float(s) for s in spacing)
    n = int(n_objects)
    groups = np.array(["A", "B"] * ((n + 1) // 2))[:n]
    groups = groups[rng.permutation(n)]
    radius = 19.0  # bounds body + paddle + bump (|q| <= 17.8) for the size jitter below
    half = np.array([18.5, 12.5, 7.0])  # object-frame box holding the bud (u, v, w)
    centres = _place_on_grid(n, shape, spacing, radius, rng)
    labels = np.zeros(tuple(shape), dtype=np.uint8 if n < 256 else np.uint16)
    info = {}
    for i in range(n):
        s = rng.uniform(0.96, 1.04, size=3)
        params = {
            "body_axes": (13.0 * s[0], 9.0 * s[1], 5.5 * s[2]),
            "paddle_axes": (5.5 * s[0], 11.0 * s[1], 3.5 * s[2]),
            "paddle_offset": 11.0 * s[0],
        }
        bump = None
        if groups[i] == "B":
            # On the dorsal surface of the paddle, off-centre towards +v.
            bump = {"centre": (11.0 * s[0], 3.0 * s[1], 3.3 * s[2]), "radius": 3.0, "height": 3.0}
        params["bump"] = bump
        rot = _random_rotation(rng)
        field = _limb_bud_field(params)
        _paint(labels, spacing, centres[i], np.minimum(np.abs(rot) @ half, radius), lambda p, R=rot, f=field: f(p @ R), i + 1)
        if bump is not None:
            bump = dict(bump, centre_world=tuple(rot @ np.asarray(bump["centre"]) + centres[i]))
        info[i + 1] = {"group": str(groups[i]), "rotation": rot, "centre": tuple(centres[i]),
                       "params": params, "bump": bump}
    return labels, spacing, info


def cell_volume(n_cells: int = 12, shape=(48, 160, 160), spacing=(1.0, 0.5, 0.5), seed: int = 0,
                radius: float = 7.0, noise: float = 0.08):
    """Cell-like blobs: randomly oriented ellipsoids whose radius varies smoothly by a few percent.

    Each cell's surface is ``|q / axes| = 1 + noise * g(direction)``, where
    ``g`` is a sum of three random low-frequency cosines of the direction, and
    ``axes`` are ``radius`` times random factors in [0.7, 1.1].

    Returns
    -------
    labels : (z, y, x) uint8/uint16 array, labels 1..n_cells
    spacing : tuple of 3 floats
    info : dict label -> {"rotation", "centre", "semi_axes"}
    """
    rng = np.random.default_rng(seed)
    spacing = tuple(float(s) for s in spacing)
    n = int(n_cells)
    bound = radius * 1.1 * (1 + 2 * noise) + max(spacing)
    centres = _place_on_grid(n, shape, spacing, bound, rng)
    labels = np.zeros(tuple(shape), dtype=np.uint8 if n < 256 else np.uint16)
    info = {}
    for i in range(n):
        axes = radius * np.sort(rng.uniform(0.7, 1.1, size=3))[::-1]
        dirs = rng.normal(size=(3, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        freq = rng.uniform(1.5, 3.0, size=3)
        phase = rng.uniform(0, 2 * np.pi, size=3)
        rot = _random_rotation(rng)

        def field(p, R=rot, axes=axes, dirs=dirs, freq=freq, phase=phase):
            q = (p @ R) / axes
            r = np.sqrt((q**2).sum(1))
            u = q / np.maximum(r, 1e-12)[:, None]
            g = np.cos(freq * (u @ dirs.T) + phase).sum(1) / 3.0
            return r - (1.0 + noise * g)

        # |g| <= 1, so the cell lies inside its ellipsoid scaled by (1 + noise).
        # Axis-aligned half-widths of the rotated ellipsoid: sqrt(sum_j (R_ij a_j)^2).
        half = np.sqrt(((rot * (axes * (1.0 + noise))) ** 2).sum(1)) + max(spacing)
        _paint(labels, spacing, centres[i], half, field, i + 1)
        info[i + 1] = {"rotation": rot, "centre": tuple(centres[i]), "semi_axes": tuple(axes)}
    return labels, spacing, info
