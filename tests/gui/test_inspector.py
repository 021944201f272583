"""'Correspondence inspector': linked markers through the engine's map, on a synthetic pair."""

from __future__ import annotations

from types import SimpleNamespace

import time

import numpy as np
import pytest

pytest.importorskip("napari")
pytest.importorskip("magicgui")

from napari_mumatch._widgets.inspector import (  # noqa: E402
    InspectorWidget,
    RayPicker,
    corresponding_vertex,
    inverse_map,
    markers_for,
    transferred_values,
)
from napari_mumatch._widgets.match import RECORDS, MatchSettings, match_config, match_surfaces  # noqa: E402
from napari_mumatch.engine.config import config_from_dict  # noqa: E402
from napari_mumatch.engine.correspondence import Correspondence  # noqa: E402
from napari_mumatch.engine.samples import ellipsoid_mesh  # noqa: E402

SMALL = {"spectral": {"n_eigen": 40}, "descriptors": {"n_eigen": 40, "n_hks": 8, "n_wks": 8}}


def fake_corr(input_map):
    return Correspondence("a", "b", np.zeros(0, int), np.zeros(0, int), np.eye(2), np.asarray(input_map), False,
                          0.0, False)


def test_inverse_map_takes_preimages_then_nearest():
    target = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [2.9, 0, 0]])
    imap = np.array([1, 1, 0, 2])  # target 3 is nobody's image; nearest image is target 2
    np.testing.assert_array_equal(inverse_map(imap, target), [2, 0, 3, 3])


def test_markers_for_both_ways():
    src = np.arange(12.0).reshape(4, 3)
    tgt = -np.arange(12.0).reshape(4, 3)
    corr = fake_corr([2, 3, 1, 0])  # a permutation: the inverse is exact
    off = np.array([0.0, 0.0, 10.0])
    s, t = markers_for(1, "source", corr, src, tgt, target_offset=off)
    np.testing.assert_array_equal(s, src[1])
    np.testing.assert_array_equal(t, tgt[3] + off)
    s, t = markers_for(3, "target", corr, src, tgt, target_offset=off)
    np.testing.assert_array_equal(s, src[1])
    np.testing.assert_array_equal(t, tgt[3] + off)
    assert corresponding_vertex(0, "source", corr.input_map, None) == 2
    with pytest.raises(ValueError):
        corresponding_vertex(0, "left", corr.input_map, None)


def test_transferred_values_follow_the_map():
    src = np.array([[0.0, 0, 0], [0, 0, 1], [0, 0, 2]])
    fs, ft = transferred_values(src, np.array([2, 0, 1, 2]))
    np.testing.assert_allclose(fs, [0, 0.5, 1])
    np.testing.assert_allclose(ft, [1, 0, 0.5, 1])


def test_ray_picker_finds_the_first_triangle_along_the_line():
    # two parallel unit squares (two triangles each) at z = 0 and z = 2, seen along -z and +z
    sq = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    v = np.vstack([sq, sq + [0, 0, 2]])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    picker = RayPicker(v, f)
    assert picker.triangle([0.8, 0.2, 5.0], [0, 0, -1]) == 2  # from above: the upper square first
    assert picker.triangle([0.8, 0.2, 1.0], [0, 0, -1]) == 2  # a line, not a half-line: origin between
    assert picker.triangle([0.8, 0.2, 1.0], [0, 0, 1]) == 0  # from below: the lower square first
    assert picker.triangle([0.2, 0.8, 5.0], [0, 0, -3]) == 3  # unnormalised direction, other triangle
    assert picker.triangle([1.5, 0.5, 5.0], [0, 0, -1]) is None  # misses
    assert picker.pick([0.9, 0.95, 5.0], [0, 0, -1]) == 6  # corner nearest to the line
    assert picker.pick([0.05, 0.9, -3.0], [0, 0, 1]) == 3
    # agrees with a brute-force check on a closed mesh, from random outside points towards the centre
    m = ellipsoid_mesh((1.0, 0.7, 0.5), 3)
    picker = RayPicker(m.vertices, m.faces)
    rng = np.random.default_rng(0)
    for _ in range(20):
        o = rng.normal(size=3) * 3
        vertex = picker.pick(o, -o)
        assert vertex is not None
        d = -o / np.linalg.norm(o)
        dist = np.linalg.norm(np.cross(m.vertices - o, d), axis=1)
        near = np.flatnonzero(dist < 0.2)
        front = near[np.argmin((m.vertices[near] - o) @ d)]  # the near side of the surface
        assert np.linalg.norm(m.vertices[vertex] - m.vertices[front]) < 0.3


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    cfg = match_config(MatchSettings(n_vertices=300, k_max=30),
                       config_from_dict({**SMALL, "cache": {"folder": str(tmp_path_factory.mktemp("cache"))}}))
    a = ellipsoid_mesh((1.0, 0.7, 0.5), 3, name="ref")
    b = ellipsoid_mesh((1.2, 0.6, 0.5), 3, name="tgt")
    gen = match_surfaces(a, [b], cfg)
    try:
        while True:
            next(gen)
    except StopIteration as stop:
        rec = stop.value
    RECORDS[rec.key] = rec
    yield rec
    RECORDS.pop(rec.key, None)


def ray_event(layer, vertex, along=-1):
    """A synthetic 3D mouse event whose ray hits ``vertex`` of ``layer`` head-on (from outside)."""
    v = np.asarray(layer.vertices[vertex], dtype=np.float64)
    centre = np.asarray(layer.vertices).mean(axis=0)
    d = (centre - v) / np.linalg.norm(centre - v)  # looking inwards, through the vertex
    tangent = np.cross(d, [0.3, 0.5, 0.8])
    world = np.asarray(layer.data_to_world(v + 1e-4 * tangent / np.linalg.norm(tangent)))
    return SimpleNamespace(position=tuple(world), view_direction=tuple(d), dims_displayed=[0, 1, 2],
                           type="mouse_move")


def test_mouse_over_vertex_places_markers_at_engine_correspondence(make_napari_viewer, record):
    viewer = make_napari_viewer()
    widget = InspectorWidget(viewer)
    viewer.window.add_dock_widget(widget, name="Correspondence inspector")
    assert (record.key, "tgt") in [v for _, v in widget._pair_choices()]
    widget.show_pair(record.key, "tgt")
    assert viewer.dims.ndisplay == 3
    src_layer, tgt_layer = viewer.layers["inspect ref"], viewer.layers["inspect tgt"]
    assert tgt_layer.vertices[:, -1].min() + tgt_layer.translate[-1] > src_layer.vertices[:, -1].max()
    imap = record.result.correspondences["tgt"].input_map
    src_v, tgt_v = record.inputs["ref"].vertices, record.inputs["tgt"].vertices
    offset = np.asarray(tgt_layer.translate)

    vertex = int(np.argmax(src_v[:, 0]))  # an extreme vertex: the ray meets the surface there first
    widget._last = 0.0
    widget._on_mouse(viewer, ray_event(src_layer, vertex))
    np.testing.assert_allclose(widget.markers.data[0], src_v[vertex])
    np.testing.assert_allclose(widget.markers.data[1], tgt_v[imap[vertex]] + offset)
    assert widget.markers.visible and f"reference vertex {vertex} <-> target vertex {imap[vertex]}" in \
        widget._status.value

    # the other way: a vertex of the target goes back to one of its preimages (exact when it has one)
    t = int(imap[vertex])
    widget._last = 0.0
    widget._on_mouse(viewer, ray_event(tgt_layer, t))
    np.testing.assert_allclose(widget.markers.data[1], tgt_v[t] + offset)
    back = np.flatnonzero(imap == t)
    assert any(np.allclose(widget.markers.data[0], src_v[s]) for s in back)

    # throttled: a move right after an update is skipped (set the last update to "now" so that a
    # slow machine does not turn this into a timing test)
    before = widget.markers.data.copy()
    widget._last = time.perf_counter() + 1.0
    widget._on_mouse(viewer, ray_event(src_layer, int(np.argmin(src_v[:, 0]))))
    np.testing.assert_array_equal(widget.markers.data, before)


def test_colour_toggle_transfers_the_function(make_napari_viewer, record):
    viewer = make_napari_viewer()
    widget = InspectorWidget(viewer)
    widget.show_pair(record.key, "tgt")
    widget._colour.value = True
    fs = viewer.layers["inspect ref"].vertex_values
    ft = viewer.layers["inspect tgt"].vertex_values
    imap = record.result.correspondences["tgt"].input_map
    # where the target vertex is an image, its value is that of one of its preimages
    for s in range(0, len(imap), 37):
        assert np.any(np.isclose(ft[imap[s]], fs[imap == imap[s]]))
    # a smooth map of two similar ellipsoids keeps x roughly: values correlate strongly
    assert np.corrcoef(fs, ft[imap])[0, 1] > 0.9
    widget._colour.value = False
    assert np.all(viewer.layers["inspect tgt"].vertex_values == 1)


def test_distortion_toggle_colours_by_the_engine_values(make_napari_viewer, record, qtbot):
    from napari_mumatch.engine.quality import local_distortion

    viewer = make_napari_viewer()
    widget = InspectorWidget(viewer)
    widget.show_pair(record.key, "tgt")
    widget._colour.value = True
    widget._distortion.value = True  # the two colourings exclude each other
    assert not widget._colour.value
    src, tgt = viewer.layers["inspect ref"], viewer.layers["inspect tgt"]
    ref_mesh, tgt_mesh = record.inputs["ref"], record.inputs["tgt"]
    imap = record.result.correspondences["tgt"].input_map
    expected = local_distortion(ref_mesh.vertices, ref_mesh.faces, tgt_mesh.vertices, tgt_mesh.faces, imap)
    assert np.all(np.isfinite(expected)) and np.ptp(expected) > 0
    qtbot.waitUntil(lambda: not widget.computing and np.allclose(src.vertex_values, expected), timeout=10000)
    np.testing.assert_allclose(tgt.vertex_values, expected[widget.inverse])  # pulled back through the map
    assert src.contrast_limits == pytest.approx((0.0, np.percentile(expected, 99)))
    assert "local distortion: median" in widget._status.value
    vertex = int(np.argmax(ref_mesh.vertices[:, 0]))
    widget._last = 0.0
    widget._on_mouse(viewer, ray_event(src, vertex))
    assert widget._status.value.endswith(f"local distortion {expected[vertex]:.3g}")
    # kept per pair: toggling again colours at once, without a new worker
    widget._distortion.value = False
    assert np.all(src.vertex_values == 1)
    widget._distortion.value = True
    assert not widget.computing
    np.testing.assert_allclose(src.vertex_values, expected)
    widget._colour.value = True
    assert not widget._distortion.value and src.contrast_limits == pytest.approx((0.0, 1.0))


def test_throttled_move_is_answered_later(make_napari_viewer, record, qtbot):
    """A move inside the throttle interval is not dropped: the last one is answered when it ends."""
    viewer = make_napari_viewer()
    widget = InspectorWidget(viewer)
    widget.show_pair(record.key, "tgt")
    src_layer = viewer.layers["inspect ref"]
    src_v = record.inputs["ref"].vertices
    a, b = int(np.argmax(src_v[:, 0])), int(np.argmin(src_v[:, 0]))
    widget._last = 0.0
    widget._on_mouse(viewer, ray_event(src_layer, a))
    np.testing.assert_allclose(widget.markers.data[0], src_v[a])
    widget._on_mouse(viewer, ray_event(src_layer, b))  # right after: throttled...
    np.testing.assert_allclose(widget.markers.data[0], src_v[a])
    qtbot.waitUntil(lambda: np.allclose(widget.markers.data[0], src_v[b]), timeout=2000)  # ...then answered


def test_show_button_needs_a_pair(make_napari_viewer, record):
    viewer = make_napari_viewer()
    saved = dict(RECORDS)
    RECORDS.clear()  # no match run yet (other test modules may have left records)
    try:
        widget = InspectorWidget(viewer)
        assert not widget._show_btn.enabled and "first" in widget._show_btn.tooltip
        assert all(w.tooltip for w in widget)
    finally:
        RECORDS.update(saved)
    widget._refresh_btn.changed.emit(True)
    assert widget._show_btn.enabled
