"""'Surfaces from labels': the plain model functions, then the Qt widget in a viewer."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

pytest.importorskip("napari")
pytest.importorskip("magicgui")

from napari_mumatch._widgets.groom import (  # noqa: E402
    GroomSettings,
    GroomWidget,
    Progress,
    groom_surfaces,
    labels_frame,
    object_notices,
    parse_labels,
    surface_layer_data,
)
from napari_mumatch.engine.errors import CancelledError, ConfigError  # noqa: E402
from napari_mumatch.engine.samples import cell_volume, ellipsoid_volume  # noqa: E402

from .conftest import run_to_end

SPACING = (2.0, 0.5, 0.5)
TRANSLATE = (10.0, -7.0, 3.0)


@pytest.fixture(scope="module")
def ellipsoid():
    labels, spacing, _ = ellipsoid_volume((6.0, 5.0, 4.0), spacing=SPACING, margin=3)
    return labels, spacing


# --------------------------------------------------------------------------- model


@pytest.mark.parametrize("text, expected", [("", None), ("  all ", None), ("3", [3]), ("1, 3,5-7", [1, 3, 5, 6, 7]),
                                            ("2,2,1", [2, 1]), (" 4 - 5 ", [4, 5])])
def test_parse_labels(text, expected):
    assert parse_labels(text) == expected


@pytest.mark.parametrize("text", ["a", "1,,2", "0", "-1", "5-3", "1.5", "1;2"])
def test_parse_labels_refuses(text):
    with pytest.raises(ConfigError, match="label number"):
        parse_labels(text)


def test_groom_surfaces_resamples_and_reports_progress(ellipsoid):
    labels, spacing = ellipsoid
    items, objects = run_to_end(groom_surfaces(labels, spacing, GroomSettings(n_vertices=400)))
    assert all(isinstance(p, Progress) for p in items)
    assert [p.stage for p in items] == ["grooming", "resampling", "resampling"]
    assert (items[0].done, items[0].total, items[0].label) == (1, 1, 1)
    [obj] = objects
    assert obj.status == "ok" and abs(obj.mesh.n_vertices - 400) <= 4 and obj.vertices == obj.mesh.n_vertices


def test_groom_surfaces_keeps_resolution_and_reports_missing(ellipsoid):
    labels, spacing = ellipsoid
    _, objects = run_to_end(groom_surfaces(labels, spacing, GroomSettings(labels=[1, 9], n_vertices=0, smooth=0.0)))
    assert [o.label for o in objects] == [1, 9]
    # smooth 0: marching cubes at 0.5 on the binary mask puts every vertex half-way between voxel centres
    frac = (objects[0].mesh.vertices / np.asarray(spacing)) % 0.5
    assert np.all(np.isclose(frac, 0.0, atol=1e-6).any(axis=1))
    assert object_notices(objects) == [("info", "label 9 has no voxels in the volume.")]


def test_groom_surfaces_stops_when_asked(ellipsoid):
    labels, spacing = ellipsoid
    stop = threading.Event()
    stop.set()
    with pytest.raises(CancelledError):
        run_to_end(groom_surfaces(labels, spacing, GroomSettings(), stop))


def test_surface_layer_data_puts_vertices_in_labels_world(ellipsoid):
    from napari.layers import Labels

    labels, spacing = ellipsoid
    layer = Labels(labels, scale=spacing, translate=TRANSLATE, name="egg")
    frame = labels_frame(layer)
    assert frame["scale"] == (1.0, 1.0, 1.0) and frame["translate"] == TRANSLATE
    _, [obj] = run_to_end(groom_surfaces(labels, spacing, GroomSettings(n_vertices=0)))
    (vertices, faces), meta, kind = surface_layer_data(obj, "egg", frame, 0)
    assert kind == "surface" and meta["name"] == "egg label 1" and meta["metadata"]["mumatch_label"] == 1
    assert vertices is obj.mesh.vertices and faces is obj.mesh.faces


def test_object_notices_levels():
    from napari_mumatch.engine.grooming import GroomedObject

    objs = [GroomedObject(1), GroomedObject(2, status="empty", message="e"),
            GroomedObject(3, status="too small", message="s"), GroomedObject(4, status="touches border", message="b")]
    assert object_notices(objs) == [("info", "e"), ("warning", "s"), ("warning", "b")]


# --------------------------------------------------------------------------- widget


@pytest.fixture
def viewer_widget(make_napari_viewer):
    viewer = make_napari_viewer()
    widget = GroomWidget(viewer)
    viewer.window.add_dock_widget(widget, name="Surfaces from labels")
    return viewer, widget


def surfaces(viewer):
    return [layer for layer in viewer.layers if layer._type_string == "surface"]


def world_points(layer, points):
    return np.array([layer.data_to_world(p) for p in points])


def test_run_button_follows_labels_layers(viewer_widget):
    viewer, widget = viewer_widget
    assert not widget._run_btn.enabled
    viewer.add_image(np.zeros((4, 4, 4)))
    assert not widget._run_btn.enabled and widget._layer.choices == ()
    layer = viewer.add_labels(np.zeros((4, 4, 4), np.uint8), name="seg")
    assert widget._run_btn.enabled and widget._layer.value is layer
    layer.name = "renamed"
    assert widget._layer.native.currentText() == "renamed"
    viewer.layers.remove(layer)
    assert not widget._run_btn.enabled and widget._layer.value is None


def test_every_option_has_a_tooltip(viewer_widget):
    _, widget = viewer_widget
    assert all(w.tooltip for w in widget)


def test_surfaces_overlay_labels_in_world(viewer_widget, ellipsoid, qtbot, monkeypatch):
    viewer, widget = viewer_widget
    labels, spacing = ellipsoid
    notes = []
    monkeypatch.setattr("napari.utils.notifications.show_info", notes.append)
    layer = viewer.add_labels(labels, scale=spacing, translate=TRANSLATE, name="egg")
    widget._labels_edit.value = "1, 5"
    widget._n.value = 600
    widget.run()
    assert widget.running and not widget._run_btn.enabled and widget._cancel_btn.enabled
    qtbot.waitUntil(lambda: not widget.running, timeout=30000)
    [surf] = surfaces(viewer)
    assert surf.name == "egg label 1" and abs(len(surf.vertices) - 600) <= 6
    np.testing.assert_allclose(surf.scale, 1.0)
    np.testing.assert_allclose(surf.translate, TRANSLATE)
    assert notes == ["label 5 has no voxels in the volume."]

    idx = np.argwhere(labels == 1)
    vox_lo, vox_hi = world_points(layer, [idx.min(0), idx.max(0)])  # voxel centres, world
    pts = world_points(surf, surf.vertices)
    sp = np.asarray(spacing)
    assert np.all(np.abs(pts.min(0) - vox_lo) <= sp) and np.all(np.abs(pts.max(0) - vox_hi) <= sp)
    # world and physical (index * spacing) boxes differ by far more than a voxel: a lost translate fails above
    assert np.all(np.abs(vox_lo - idx.min(0) * sp) > sp)
    assert not widget._cancel_btn.enabled and widget._run_btn.enabled


def test_cancel_adds_nothing(viewer_widget, qtbot):
    viewer, widget = viewer_widget
    labels, spacing, _ = cell_volume(seed=1)
    viewer.add_labels(labels, scale=spacing, name="cells")
    widget.run()
    run = widget._run
    qtbot.waitUntil(lambda: widget._status.value.startswith("grooming"), timeout=20000)
    widget.cancel()
    assert run.stop.is_set()
    qtbot.waitUntil(lambda: not widget.running, timeout=20000)
    # the engine's helper thread stops before its next label too
    qtbot.waitUntil(lambda: not any(t.name == "mumatch-groom" for t in threading.enumerate()), timeout=20000)
    qtbot.wait(300)  # any late signal from the worker would land here
    assert surfaces(viewer) == []
    assert widget._status.value == "cancelled." and widget._run_btn.enabled and not widget._cancel_btn.enabled


@pytest.mark.parametrize("use_process", [True, False])
def test_surface_layers_are_built_in_the_worker(viewer_widget, ellipsoid, qtbot, monkeypatch, use_process):
    """The worker builds the layer-data tuples (by default in the widget's child interpreter, so
    never in this process; else on the worker thread); the main thread only adds the finished layers."""
    from napari_mumatch._widgets import groom as groom_module

    viewer, widget = viewer_widget
    widget.use_process = use_process
    labels, spacing = ellipsoid
    viewer.add_labels(labels, scale=spacing, name="egg")
    widget._n.value = 300
    threads, added = [], []
    real = groom_module.surface_layer_data
    monkeypatch.setattr(groom_module, "surface_layer_data",
                        lambda *a, **k: threads.append(threading.get_ident()) or real(*a, **k))
    original = widget._add_one
    monkeypatch.setattr(widget, "_add_one", lambda item: added.append(item) or original(item))
    widget.run()
    qtbot.waitUntil(lambda: not widget.running, timeout=30000)
    if use_process:
        assert threads == [] and widget.child_process.alive and widget.child_process.pid != os.getpid()
    else:
        assert threads and threading.main_thread().ident not in threads
    [((v, f), meta, kind)] = added
    assert kind == "surface" and v.shape[1] == 3 and meta["name"] == "egg label 1"
    assert widget._status.value == "1 surface(s) from 1 label(s)."
