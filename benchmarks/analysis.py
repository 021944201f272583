"""Shape analysis benchmark: GPA and permutation-test speed, ANOVA calibration and power, morphing.

Synthetic collections: an ellipsoid (semi-axes 1, 0.7, 0.5; 2562 vertices) deformed
smoothly at random (radial factor ``1 + amp * sum_k c_k b_k(x)``, ``b_k`` the 9
polynomials of degree <= 2 in the unit-sphere coordinates, ``c_k ~ N(0, 1)``),
then moved by a random similarity (rotation, scale in [0.5, 2], translation).
Group B can carry a radial Gaussian bump of relative height ``h`` and width
``0.3`` at a fixed vertex. Tables:

1. GPA of 100 x 2000 vertices (the first 2000 rows of the ellipsoid) - time.
2. Procrustes ANOVA and the vertexwise test with 999 permutations - time.
3. Procrustes ANOVA false-positive rate under the null (two groups of 10, no
   bump) over ``--seeds`` collections, and the vertexwise test's family-wise
   rate after Benjamini-Hochberg (any vertex with q < 0.05).
4. Power with a planted bump: ANOVA p < 0.05, and the vertexwise test finding
   the bump's centre (uncorrected p < 0.05, and q < 0.05). With P permutations
   the smallest p is 1/(P+1), so BH over 2562 vertices can only reject when
   at least ~2562 / (0.05 (P+1)) vertices (51 for P = 999) reach that p.
5. Morphing N ~ 2000 vertices, 20 steps: a 90-degree rotation (an isometric
   path exists) and an ellipsoid to a bent, stretched ellipsoid; preconditioned
   L-BFGS (default) against scipy's L-BFGS-B.

    python benchmarks/analysis.py [--seeds 100] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from _common import machine, table

from napari_mumatch.engine.mesh import edges
from napari_mumatch.engine.morph import morph, path_energy
from napari_mumatch.engine.procrustes import gpa
from napari_mumatch.engine.samples import disc_mesh, ellipsoid_mesh, sphere_mesh
from napari_mumatch.engine.statistics import fdr_bh, procrustes_anova, vertexwise_permutation_test

SPHERE = sphere_mesh(4).vertices  # unit-sphere coordinates of the ellipsoid's vertices
AXES = np.array([1.0, 0.7, 0.5])
BUMP_AT = 7  # vertex carrying the planted bump
WIDTH = 0.3


def _basis(U):
    x, y, z = U.T
    return np.stack([x, y, z, x * y, y * z, z * x, x * x - y * y, 3 * z * z - 1, np.ones_like(x)])


BASIS = _basis(SPHERE)


def specimen(rng, amp=0.02, bump=0.0, move=True):
    """One smoothly deformed ellipsoid (optionally with the bump), in a random pose."""
    radial = 1 + amp * (rng.normal(size=len(BASIS)) @ BASIS)
    if bump:
        r = np.linalg.norm(SPHERE - SPHERE[BUMP_AT], axis=1)
        radial = radial + bump * np.exp(-((r / WIDTH) ** 2))
    V = SPHERE * AXES * radial[:, None]
    if move:
        V = rng.uniform(0.5, 2) * V @ Rotation.random(random_state=rng).as_matrix() + rng.normal(0, 5, 3)
    return V


def collection(seed, n_per=10, bump=0.0, amp=0.02):
    rng = np.random.default_rng(seed)
    X = np.stack([specimen(rng, amp, bump if i >= n_per else 0.0) for i in range(2 * n_per)])
    return X, np.repeat([0, 1], n_per)


def timed(f, repeat=3):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_gpa():
    rng = np.random.default_rng(0)
    X = np.stack([specimen(rng)[:2000] for _ in range(100)])
    t, res = timed(lambda: gpa(X))
    return [{"n x N": "100 x 2000", "time [s]": t, "iterations": res.iterations, "converged": res.converged,
             "median distance": float(np.median(res.distances))}]


def bench_permutations():
    rows = []
    for n in (20, 50, 100):
        rng = np.random.default_rng(n)
        X = gpa(np.stack([specimen(rng)[:2000] for _ in range(n)])).aligned
        g = np.repeat([0, 1], n // 2)
        ta, _ = timed(lambda: procrustes_anova(X, g, 999), 2)
        tv, _ = timed(lambda: vertexwise_permutation_test(X, g, 999), 1)
        rows.append({"n x N": f"{n} x 2000", "permutations": 999, "ANOVA [s]": ta, "vertexwise [s]": tv})
    return rows


def bench_null_and_power(seeds, heights, n_perm):
    rows = []
    for h in heights:
        p_anova, fwe, found, raw, outside = [], [], [], [], []
        far = np.linalg.norm(SPHERE - SPHERE[BUMP_AT], axis=1) > 3 * WIDTH
        t = time.perf_counter()
        for s in range(seeds):
            X, g = collection(1000 + s, bump=h)
            aligned = gpa(X).aligned
            p_anova.append(procrustes_anova(aligned, g, n_perm, seed=s)["p_value"])
            pv = vertexwise_permutation_test(aligned, g, n_perm, seed=s)
            q = fdr_bh(pv)
            raw.append(pv[BUMP_AT] < 0.05)
            fwe.append(np.any(q < 0.05))
            found.append(q[BUMP_AT] < 0.05)
            outside.append(np.mean(q[far] < 0.05))
        p = np.array(p_anova)
        rows.append({
            "bump height": h, "seeds": seeds, "ANOVA p<0.05": float(np.mean(p < 0.05)),
            "ANOVA p<0.01": float(np.mean(p < 0.01)), "median p": float(np.median(p)),
            "vertexwise any q<0.05": float(np.mean(fwe)), "centre p<0.05": float(np.mean(raw)),
            "centre q<0.05": float(np.mean(found)),
            "far vertices q<0.05": float(np.mean(outside)), "time [s]": time.perf_counter() - t,
        })
    return rows


def _edge_dev(frames, E):
    L = np.linalg.norm(frames[:, E[:, 0]] - frames[:, E[:, 1]], axis=2)
    return float(np.max(np.abs(L / L[0] - 1)))


def bench_morph(quick):
    disc = disc_mesh(25, height=0.5)  # 1951 vertices
    V1 = disc.vertices
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    cases = [("disc, 90-degree turn", V1, V1 @ turn, disc.faces, False)]
    m = ellipsoid_mesh((1.0, 0.7, 0.5), 4)
    W = m.vertices
    bent = W * [1.3, 1, 1] + np.c_[np.zeros(len(W)), np.zeros(len(W)), 0.4 * W[:, 0] ** 2]
    cases.append(("ellipsoid -> bent, stretched", W, bent, m.faces, True))
    rows = []
    methods = [("pcg-lbfgs", 40)] + ([] if quick else [("scipy", 300)])
    for name, A, B, F, align in cases:
        E = edges(F)
        s = np.linspace(0, 1, 21)[:, None, None]
        lin = (1 - s) * A + s * B
        e_lin = path_energy(lin, E)
        for method, it in methods:
            t = time.perf_counter()
            frames, info = morph(A, B, F, n_steps=20, align=align, method=method, max_iter=it, return_info=True)
            rows.append({
                "case": name, "N": len(A), "method": method, "max_iter/level": it,
                "time [s]": time.perf_counter() - t, "iterations": sum(info["iterations"]),
                "energy / linear": path_energy(frames, E) / e_lin,
                "max edge change": _edge_dev(frames, E), "linear: max edge change": _edge_dev(lin, E),
            })
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--quick", action="store_true", help="20 seeds, 199 permutations, no scipy morph")
    args = ap.parse_args()
    seeds, n_perm = (20, 199) if args.quick else (args.seeds, 999)
    print(machine())
    print("\n## GPA\n")
    print(table(bench_gpa()))
    print("\n## Permutation tests (999 permutations)\n")
    print(table(bench_permutations()))
    print(f"\n## Null (bump 0) and power: two groups of 10, {n_perm} permutations\n")
    print(table(bench_null_and_power(seeds, [0.0, 0.05, 0.1, 0.2, 0.3], n_perm)))
    print("\n## Morphing, 20 steps\n")
    print(table(bench_morph(args.quick)))


if __name__ == "__main__":
    main()
