"""Synthetic samples: analytic formulas, meshes and deterministic label volumes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from napari_mumatch.engine import samples
from napari_mumatch.engine.errors import VolumeError
from napari_mumatch.engine.mesh import (
    boundary_edges, connected_components, enclosed_volume, face_areas, is_edge_manifold, surface_area,
)


def test_ellipsoid_area_known_cases():
    assert samples.ellipsoid_area(2, 2, 2) == pytest.approx(4 * np.pi * 4)
    # Prolate spheroid (a > b = c): 2 pi b^2 (1 + a / (b e) arcsin e), e^2 = 1 - b^2 / a^2.
    a, b = 3.0, 1.5
    e = np.sqrt(1 - b**2 / a**2)
    assert samples.ellipsoid_area(b, a, b) == pytest.approx(2 * np.pi * b**2 * (1 + a / (b * e) * np.arcsin(e)), rel=1e-10)
    # Oblate spheroid (a = b > c): 2 pi a^2 (1 + (1 - e^2) / e artanh e), e^2 = 1 - c^2 / a^2.
    a, c = 3.0, 1.0
    e = np.sqrt(1 - c**2 / a**2)
    assert samples.ellipsoid_area(a, c, a) == pytest.approx(2 * np.pi * a**2 * (1 + (1 - e**2) / e * np.arctanh(e)), rel=1e-10)


def test_ellipsoid_formulas_match_a_fine_mesh():
    m = samples.ellipsoid_mesh((3.0, 2.0, 1.0), subdivisions=6)
    assert surface_area(m.vertices, m.faces) == pytest.approx(samples.ellipsoid_area(3, 2, 1), rel=2e-4)
    assert enclosed_volume(m.vertices, m.faces) == pytest.approx(samples.ellipsoid_volume_analytic(3, 2, 1), rel=5e-4)


@pytest.mark.parametrize("k", [0, 2, 3])
def test_sphere_mesh(k):
    m = samples.sphere_mesh(k, radius=2.0)
    assert m.n_vertices == 10 * 4**k + 2 and m.n_faces == 20 * 4**k
    assert np.allclose(np.linalg.norm(m.vertices, axis=1), 2.0)
    assert len(boundary_edges(m.faces)) == 0 and is_edge_manifold(m.faces)
    assert enclosed_volume(m.vertices, m.faces) > 0  # outward
    assert m.n_vertices - len(np.unique(np.sort(np.r_[m.faces[:, :2], m.faces[:, 1:], m.faces[:, ::2]], 1), axis=0)) + m.n_faces == 2


def test_disc_mesh_is_an_open_upward_disc():
    m = samples.disc_mesh(n_rings=8, radius=2.0, height=0.5)
    assert m.n_vertices == 1 + 3 * 8 * 9
    assert len(boundary_edges(m.faces)) == 6 * 8  # the outer ring
    assert is_edge_manifold(m.faces) and len(np.unique(connected_components(m.n_vertices, m.faces))) == 1
    v = m.vertices[m.faces]
    assert (np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])[:, 2] > 0).all()
    assert face_areas(m.vertices, m.faces).min() > 0
    assert m.vertices[:, 2].max() == pytest.approx(0.5) and m.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-12)


def test_ellipsoid_volume_voxel_count():
    labels, spacing, info = samples.ellipsoid_volume((10.0, 12.0, 16.0), (2.0, 0.5, 0.5))
    assert spacing == (2.0, 0.5, 0.5) and set(np.unique(labels)) == {0, 1}
    vox = labels.sum() * np.prod(spacing)
    assert vox == pytest.approx(info["volume"], rel=0.01)
    assert not labels[0].any() and not labels[-1].any()  # margin all round


def test_limb_buds_deterministic_groups_and_layout():
    a = samples.limb_bud_volume(n_objects=8, seed=3)
    b = samples.limb_bud_volume(n_objects=8, seed=3)
    c = samples.limb_bud_volume(n_objects=8, seed=4)
    labels, spacing, info = a
    assert np.array_equal(labels, b[0]) and not np.array_equal(labels, c[0])
    assert spacing == (2.0, 0.5, 0.5)
    assert sorted(np.unique(labels)) == list(range(9))
    groups = [info[k]["group"] for k in range(1, 9)]
    assert groups.count("A") == 4 and groups.count("B") == 4
    assert groups == [b[2][k]["group"] for k in range(1, 9)]
    for k, d in info.items():
        assert np.allclose(d["rotation"] @ d["rotation"].T, np.eye(3)) and np.linalg.det(d["rotation"]) == pytest.approx(1)
        assert (d["bump"] is None) == (d["group"] == "A")
        mask = labels == k
        assert ndi.label(mask)[1] == 1  # one piece
        # Off the border, and no other label in contact.
        assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
                    or mask[:, :, 0].any() or mask[:, :, -1].any())
        ring = ndi.binary_dilation(mask, iterations=2) & ~mask
        assert set(np.unique(labels[ring])) <= {0, k}


def test_limb_bud_bump_where_info_says():
    labels, spacing, info = samples.limb_bud_volume(n_objects=8, seed=0)
    sp = np.asarray(spacing)

    def inside(k, q):
        p = info[k]["rotation"] @ np.asarray(q) + np.asarray(info[k]["centre"])
        return labels[tuple(np.round(p / sp).astype(int))] == k

    for k, d in info.items():
        pa, ba = d["params"]["paddle_axes"], d["params"]["body_axes"]
        # The bump's place, 1 unit further out than the plain paddle surface (~3.7).
        q = (d["params"]["paddle_offset"], 3.0 * ba[1] / 9.0, 3.3 * pa[2] / 3.5 + 1.5)
        assert inside(k, q) == (d["group"] == "B"), k
        if d["bump"] is not None:
            assert np.allclose(d["bump"]["centre_world"], d["rotation"] @ np.asarray(d["bump"]["centre"]) + d["centre"])
        assert inside(k, (0.0, 0.0, 0.0))  # the centre is inside every bud


def test_cell_volume():
    labels, spacing, info = samples.cell_volume(n_cells=12, seed=5)
    again = samples.cell_volume(n_cells=12, seed=5)[0]
    assert np.array_equal(labels, again)
    assert sorted(np.unique(labels)) == list(range(13)) and sorted(info) == list(range(1, 13))
    for k, d in info.items():
        mask = labels == k
        assert ndi.label(mask)[1] == 1
        vol = mask.sum() * np.prod(spacing)
        # Mild noise: volume within ~25 % of the underlying ellipsoid's.
        assert vol == pytest.approx(samples.ellipsoid_volume_analytic(*d["semi_axes"]), rel=0.25)


def test_too_many_objects_is_a_clear_error():
    with pytest.raises(VolumeError, match="do not fit"):
        samples.limb_bud_volume(n_objects=50, shape=(20, 40, 40))
