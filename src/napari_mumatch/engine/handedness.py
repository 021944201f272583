"""The hand of a map decided by how well each hand's map fits after a non-rigid alignment.

:func:`.match._choose_hand` compares rigid and similarity fits of the two hands. On shapes
that differ in shape rather than in pose (teeth of different families) those fits are close
for many mirror pairs: on all 666 TEETH pairs its hand was wrong, at a cost, on 77 (mean
landmark error 10.2 against 6.2 with the better hand of each pair). A better cue is what is
left after a smooth deformation: each hand's best map is refined by the last two stages of
the coupled refinement (:func:`.nonrigid.coupled_refine`), and the hand whose refined map
leaves the smaller residual after a similarity transform plus a displacement in the source's
first 16 eigenfunctions wins (:func:`fit_residual`). The wrong hand needs a contorted
deformation to reach the surface and keeps a larger residual.

It decides only where the shapes fit a similarity (RMS residual of the better hand at most
``match.reflection_fit_residual``): between posed bodies (FAUST) a mirror map of a
near-symmetric body can fit a deformation as well as the right one, and the extrinsic rule
stays. It also leaves the decision to that rule when the two maps' intrinsic distortions
disagree with it by more than ``match.reflection_fit_distortion``, and when the two residuals
are within ``match.reflection_fit_margin`` of each other (a near-symmetric shape fits both
hands alike). Chosen on both hands' maps of all 666 TEETH and 45 FAUST pairs
(docs/benchmarks.md): TEETH 10.2 -> 7.4 (26 costly wrong hands instead of 77), FAUST
unchanged, 0 flipped.
"""

from __future__ import annotations

import numpy as np

from .nonrigid import DEFORM_SIZES, _centred, coupled_refine, smooth_fit

FIT_EIGENFUNCTIONS = 16  # displacement basis of the residual (32 separated the hands less well)


def fit_residual(p2p_21, vertices1, vertices2, evecs2, mass1, mass2, reflect: bool, size: int = FIT_EIGENFUNCTIONS):
    """RMS distance, relative to sqrt(area), between shape 2 moved by the best similarity
    transform (of the given hand) plus the best displacement in its first ``size``
    eigenfunctions, and the images of its vertices on shape 1."""
    a2 = float(np.sum(mass2))
    y = _centred(vertices1, float(np.sum(mass1)))[np.asarray(p2p_21)]
    deformed = smooth_fit(_centred(vertices2, a2), y, evecs2[:, :size] * np.sqrt(a2), np.asarray(mass2) / a2, reflect)
    return float(np.sqrt(np.mean(np.sum((y - deformed) ** 2, axis=1))))


def hand_by_fit(best: dict, target, source, mc, residual, threads: int = 1):
    """The hand the non-rigid fits decide: ``(decision, scores)``.

    ``decision`` is ``True`` (mirror) or ``False`` (direct) when the fits decide, else ``None``
    (the extrinsic rule's choice stands); ``scores`` holds each hand's fit residual
    (``"fit-direct"``, ``"fit-mirror"``), empty when the shapes do not fit a similarity.
    ``best`` maps each hand to its best candidate ``(name, reflected, C, p2p, distortion)``
    on the prepared meshes ``target`` (shape 1) and ``source`` (shape 2); ``residual(p2p,
    reflected)`` is the similarity-fit residual of :func:`.match.extrinsic_residual`. The two
    refinements run on ``threads`` threads; the result does not depend on it.
    """
    from .threads import parallel_map

    def refine(reflected):
        p2p = coupled_refine(best[reflected][3], target.vertices, source.vertices, target.evecs, source.evecs,
                             target.mass, source.mass, reflected, deform_sizes=DEFORM_SIZES[-2:],
                             iterations=mc.input_refine_extrinsic_iterations,
                             spectral_weight=mc.coupled_spectral_weight, k=mc.k)
        return p2p, residual(p2p, reflected)

    refined = dict(zip((False, True), parallel_map(refine, (False, True), threads)))
    if min(r for _, r in refined.values()) > mc.reflection_fit_residual:
        return None, {}
    fit = {h: fit_residual(p2p, target.vertices, source.vertices, source.evecs, target.mass, source.mass, h)
           for h, (p2p, _) in refined.items()}
    scores = {"fit-direct": fit[False], "fit-mirror": fit[True]}
    distortion = best[True][4] / max(best[False][4], 1e-12)
    limit, margin = mc.reflection_fit_distortion, mc.reflection_fit_margin
    if fit[True] < margin * fit[False] and distortion < limit:
        return True, scores
    if fit[False] < margin * fit[True] and distortion > 1 / limit:
        return False, scores
    return None, scores
