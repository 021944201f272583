"""'Match to reference': the plain model functions, then the Qt widget in a viewer."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("napari")
pytest.importorskip("magicgui")

from napari_mumatch._widgets.match import (  # noqa: E402
    RECORDS,
    MatchSettings,
    MatchWidget,
    Progress,
    aligned_shapes,
    export_paths,
    export_results,
    layer_mesh,
    match_config,
    match_surfaces,
)
from napari_mumatch.engine.config import config_from_dict  # noqa: E402
from napari_mumatch.engine.errors import CancelledError, MumatchError  # noqa: E402
from napari_mumatch.engine.samples import ellipsoid_mesh  # noqa: E402

from .conftest import run_to_end

AXES = [(1.0, 0.7, 0.5), (1.15, 0.65, 0.45), (0.9, 0.8, 0.55)]
SMALL = {"spectral": {"n_eigen": 40}, "descriptors": {"n_eigen": 40, "n_hks": 8, "n_wks": 8}}
SETTINGS = MatchSettings(n_vertices=300, k_max=30)


@pytest.fixture
def config(tmp_path):
    return match_config(SETTINGS, config_from_dict({**SMALL, "cache": {"folder": str(tmp_path / "cache")}}))


@pytest.fixture(scope="module")
def meshes():
    return [ellipsoid_mesh(a, 3, name=f"egg{i}") for i, a in enumerate(AXES)]


def engine_collection(meshes, config):
    from napari_mumatch.engine.cache import Cache
    from napari_mumatch.engine.collection import match_collection
    from napari_mumatch.engine.prepare import prepare

    cache = Cache(config.cache.folder, enabled=True)
    prepared = {m.name: prepare(m, config, cache) for m in meshes}
    ref = prepared.pop(meshes[0].name)
    return match_collection(ref, prepared, config)


# --------------------------------------------------------------------------- model


def test_match_config_applies_settings():
    cfg = match_config(MatchSettings(n_vertices=500, pmf=False, reflection="never", k=6, k_max=40, w_orient=0.0,
                                     rigid_starts=False))
    assert cfg.resample.n_vertices == 500 and not cfg.match.pmf and cfg.match.reflection == "never"
    assert (cfg.match.k, cfg.match.k_max, cfg.match.w_orient, cfg.match.rigid_starts) == (6, 40, 0.0, False)
    with pytest.raises(MumatchError, match="k_max"):
        match_config(MatchSettings(k_max=1))


def test_match_surfaces_equals_engine_collection(meshes, config):
    items, record = run_to_end(match_surfaces(meshes[0], meshes[1:], config))
    assert all(isinstance(p, Progress) for p in items)
    assert [(p.stage, p.done) for p in items] == [("preparing", 0), ("preparing", 1), ("preparing", 2),
                                                  ("matching", 0), ("matching", 1), ("matching", 2)]
    expected = engine_collection(meshes, config)
    assert record.targets == ["egg1", "egg2"] and record.result.names == expected.names
    for name in record.targets:
        np.testing.assert_array_equal(record.result.correspondences[name].p2p, expected.correspondences[name].p2p)
        np.testing.assert_array_equal(record.result.correspondences[name].input_map,
                                      expected.correspondences[name].input_map)
    np.testing.assert_allclose(record.result.std, expected.std)


def test_match_surfaces_stops_when_asked(meshes, config):
    import threading

    stop = threading.Event()
    gen = match_surfaces(meshes[0], meshes[1:], config, stop)
    next(gen)
    stop.set()
    with pytest.raises(CancelledError):
        run_to_end(gen)


def test_hub_check_replaces_a_wrong_reference_map(config, monkeypatch):
    """``hubs=2``: a reference map spoilt to the mirror image of the truth is found through the hubs and
    replaced by a path; without the check the analysis keeps the spoilt map."""
    import dataclasses

    from scipy.spatial import cKDTree

    import napari_mumatch.engine.match as engine_match
    from napari_mumatch.engine.mesh import Mesh, surface_area
    from napari_mumatch.engine.samples import bumpy_shape

    sphere = ellipsoid_mesh((1, 1, 1), 3)
    base = bumpy_shape(sphere.vertices)  # asymmetric: one right map; all copies share the vertex order
    cells = [Mesh(base * [1 + 0.06 * k, 1 - 0.04 * k, 1 + 0.03 * k], sphere.faces, name=f"cell{k}") for k in range(5)]
    mirror = cKDTree(base).query(base * [-1, 1, 1])[1]
    real = engine_match.match

    def spoilt(a, b, cfg, **kw):
        c = real(a, b, cfg, **kw)
        return dataclasses.replace(c, input_map=mirror) if (a.name, b.name) == ("cell0", "cell2") else c

    monkeypatch.setattr(engine_match, "match", spoilt)
    truth = np.arange(len(base))

    def error(m, name):  # mean distance to the true image / sqrt(area)
        v = cells[int(name[-1])].vertices
        return np.linalg.norm(v[m] - v[truth], axis=1).mean() / np.sqrt(surface_area(v, sphere.faces))

    items, plain = run_to_end(match_surfaces(cells[0], cells[1:], config))
    assert plain.checked == [] and error(plain.result.correspondences["cell2"].input_map, "cell2") > 0.3
    items, record = run_to_end(match_surfaces(cells[0], cells[1:], config, hubs=2))
    checking = [p for p in items if p.stage == "checking"]
    assert len(checking) == 5 and checking[-1].done == checking[-1].total == 5  # 3 + 2 hub pairs
    assert "cell2" in record.checked
    corr = record.result.correspondences["cell2"]
    assert error(corr.input_map, "cell2") < 0.05 and not corr.reflected
    # what the analysis uses: the resampled map, each reference vertex at its true place on cell2
    ref = record.result.reference
    scale = lambda k: np.array([1 + 0.06 * k, 1 - 0.04 * k, 1 + 0.03 * k])  # noqa: E731
    placed = record.result.corresponded[record.result.names.index("cell2")]
    assert np.linalg.norm(placed - ref.vertices * scale(2) / scale(0), axis=1).mean() < 0.05 * np.sqrt(ref.area)
    for name in set(record.targets) - set(record.checked):  # the others as matched
        np.testing.assert_array_equal(record.result.correspondences[name].input_map,
                                      plain.result.correspondences[name].input_map)
    strict = config.replace("consistency", max_disagreeing=0.0)  # any disagreement: no consensus to trust
    items, kept = run_to_end(match_surfaces(cells[0], cells[1:], strict, hubs=2))
    assert kept.checked == [] and "too many for a consensus" in kept.check_note
    np.testing.assert_array_equal(kept.result.correspondences["cell2"].input_map, mirror)


def test_aligned_shapes_are_at_mean_size(meshes, config):
    _, record = run_to_end(match_surfaces(meshes[0], meshes[1:], config))
    aligned = aligned_shapes(record.result)
    mean = record.result.mean
    assert aligned.shape == record.result.corresponded.shape
    size = np.sqrt(np.mean(np.sum(mean ** 2, axis=1)))
    np.testing.assert_allclose(np.sqrt(np.mean(np.sum(aligned ** 2, axis=2), axis=1)), size)  # each at mean size
    avg = aligned.mean(axis=0)  # the Procrustes mean up to its unit-size normalisation
    c = np.sum(avg * mean) / np.sum(mean * mean)
    assert 0.95 < c <= 1.0 + 1e-9
    np.testing.assert_allclose(avg, c * mean, atol=1e-6 * size)


def test_export_writes_cli_csv_and_refuses_overwrite(meshes, config, tmp_path):
    from napari_mumatch.engine.correspondence import format_csv
    from napari_mumatch.engine.mesh_io import read_mesh

    _, record = run_to_end(match_surfaces(meshes[0], meshes[1:], config))
    out = tmp_path / "out"
    written = export_results(record, out)
    assert sorted(p.name for p in written) == ["egg0__egg1.csv", "egg0__egg2.csv", "egg0__mean.ply"]
    corr = record.result.correspondences["egg2"]
    assert (out / "egg0__egg2.csv").read_text() == format_csv(corr.input_map, meshes[0].vertices, meshes[2].vertices)
    mean = read_mesh(out / "egg0__mean.ply")
    np.testing.assert_allclose(mean.point_data["std"], record.result.std)
    before = {p: p.stat().st_mtime_ns for p in written}
    (out / "egg0__mean.ply").unlink()
    with pytest.raises(MumatchError, match="already exists"):
        export_results(record, out)
    assert not (out / "egg0__mean.ply").exists()  # checked first: nothing written
    assert export_results(record, out, force=True) == written
    assert all(p.exists() for p in before)


def test_export_names_are_safe(meshes, config):
    _, record = run_to_end(match_surfaces(meshes[0], meshes[1:], config))
    record.inputs["a/b c"] = record.inputs.pop("egg1")
    record.result.correspondences["a/b c"] = record.result.correspondences.pop("egg1")
    assert export_paths(record, "/x")["a/b c"].name == "egg0__a_b_c.csv"


# --------------------------------------------------------------------------- widget


@pytest.fixture
def viewer_widget(make_napari_viewer, tmp_path):
    viewer = make_napari_viewer()
    widget = MatchWidget(viewer)
    widget.base_config = config_from_dict({**SMALL, "cache": {"folder": str(tmp_path / "cache")}})
    widget._n.value, widget._k_max.value = SETTINGS.n_vertices, SETTINGS.k_max
    viewer.window.add_dock_widget(widget, name="Match to reference")
    return viewer, widget


def add_eggs(viewer, meshes):
    return [viewer.add_surface((m.vertices, m.faces), name=m.name) for m in meshes]


def run_widget(widget, qtbot):
    widget.run()
    assert widget.running and widget._cancel_btn.enabled and not widget._run_btn.enabled
    qtbot.waitUntil(lambda: not widget.running, timeout=60000)


def test_button_needs_two_surfaces_and_targets_default_to_others(viewer_widget, meshes):
    viewer, widget = viewer_widget
    assert not widget._run_btn.enabled
    a = viewer.add_surface((meshes[0].vertices, meshes[0].faces), name="a")
    assert not widget._run_btn.enabled
    b, c = (viewer.add_surface((m.vertices, m.faces), name=n) for m, n in zip(meshes[1:], "bc"))
    assert widget._run_btn.enabled and widget._reference.value is a
    assert list(widget._targets.value) == [b, c]
    widget._reference.value = b
    assert list(widget._targets.value) == [a, c]
    assert layer_mesh(a).name == "a" and np.array_equal(layer_mesh(a).vertices, meshes[0].vertices)


def test_every_option_has_a_tooltip(viewer_widget):
    _, widget = viewer_widget
    assert all(w.tooltip for w in widget) and all(w.tooltip for w in widget._advanced)


def test_widget_matches_like_engine_and_adds_variance(viewer_widget, meshes, qtbot):
    viewer, widget = viewer_widget
    ref, *_ = add_eggs(viewer, meshes)
    widget._show_aligned.value = True
    run_widget(widget, qtbot)
    record = widget.record
    assert record is not None and RECORDS[record.key] is record
    assert ref.metadata["mumatch"] == {"targets": ["egg1", "egg2"], "record": record.key}
    expected = engine_collection(meshes, match_config(SETTINGS, widget.base_config))
    for name in ("egg1", "egg2"):
        np.testing.assert_array_equal(record.result.correspondences[name].p2p, expected.correspondences[name].p2p)
    mean = viewer.layers["mean shape (std, pixel)"]
    std = mean.vertex_values
    assert np.all(np.isfinite(std)) and std.min() >= 0 and std.max() > 0
    assert mean.contrast_limits == [0.0, pytest.approx(std.max())]
    # beside the reference along x, not over it
    assert mean.vertices[:, -1].min() > ref.vertices[:, -1].max()
    aligned = [la for la in viewer.layers if la.name.startswith("aligned ")]
    assert len(aligned) == 3 and not any(la.visible for la in aligned)
    assert "pixel" in widget._legend.value and widget._export_btn.enabled


@pytest.mark.parametrize("use_process", [True, False])
def test_rerun_uses_cache(viewer_widget, meshes, qtbot, monkeypatch, use_process):
    viewer, widget = viewer_widget
    widget.use_process = use_process
    add_eggs(viewer, meshes)
    run_widget(widget, qtbot)
    first = widget.record
    assert not first.result.reference.from_cache
    from napari_mumatch.engine import prepare as prep

    def fail(*a, **k):
        raise AssertionError("prepared again instead of using the cache")

    monkeypatch.setattr(prep, "_compute", fail)  # in this process (use_process False)
    run_widget(widget, qtbot)
    assert widget.record is not first and widget.record.result.reference.from_cache
    np.testing.assert_array_equal(widget.record.result.std, first.result.std)
    assert sum(la.name.startswith("mean shape") for la in viewer.layers) == 1


def test_cancel_keeps_nothing(viewer_widget, meshes, qtbot, tmp_path):
    viewer, widget = viewer_widget
    add_eggs(viewer, meshes)
    cache = tmp_path / "cancel-cache"
    widget.base_config = config_from_dict({**SMALL, "cache": {"folder": str(cache)}})
    widget.run()
    run = widget._run
    widget.cancel()
    assert run.stop.is_set()
    qtbot.waitUntil(lambda: not widget.running, timeout=60000)
    qtbot.wait(200)
    assert widget.record is None and widget._status.value == "cancelled."
    assert not any(la.name.startswith("mean shape") for la in viewer.layers)
    assert not widget._export_btn.enabled and widget._run_btn.enabled
    assert not [p for p in tmp_path.rglob("*") if ".part" in p.name]  # no half-written cache entry or file


def test_failed_pair_is_notified_and_others_go_on(viewer_widget, meshes, qtbot, monkeypatch):
    viewer, widget = viewer_widget
    add_eggs(viewer, meshes)
    tiny = viewer.add_surface((np.zeros((3, 3)), np.array([[0, 1, 2]])), name="tiny")  # zero area
    assert tiny in widget._targets.value
    notes = []
    monkeypatch.setattr("napari.utils.notifications.show_warning", notes.append)
    run_widget(widget, qtbot)
    assert widget.record.targets == ["egg1", "egg2"] and list(widget.record.result.failures) == ["tiny"]
    assert len(notes) == 1 and notes[0].startswith("tiny: ") and "\n" not in notes[0]


def test_screenshot_of_variance_is_not_blank(viewer_widget, meshes, qtbot):
    viewer, widget = viewer_widget
    add_eggs(viewer, meshes)
    run_widget(widget, qtbot)
    for layer in viewer.layers:
        layer.visible = layer.name.startswith("mean shape")
    viewer.dims.ndisplay = 3
    viewer.window.show()
    viewer.reset_view()
    shot = viewer.screenshot(canvas_only=True)
    assert shot.ndim == 3 and float(shot[..., :3].std()) > 5.0


def test_engine_error_is_a_notification(viewer_widget, meshes, qtbot, monkeypatch):
    viewer, widget = viewer_widget
    viewer.add_surface((np.zeros((3, 3)), np.array([[0, 1, 2]])), name="flat ref")  # zero area: cannot be prepared
    add_eggs(viewer, meshes[:1])
    errors = []
    monkeypatch.setattr("napari.utils.notifications.show_error", errors.append)
    run_widget(widget, qtbot)
    assert len(errors) == 1 and errors[0].startswith("reference flat ref: ") and widget.record is None


@pytest.mark.parametrize("name, cls", [("Match to reference", "MatchWidget"),
                                       ("Correspondence inspector", "InspectorWidget")])
def test_widgets_open_from_plugin_menu(make_napari_viewer, name, cls):
    viewer = make_napari_viewer()
    _, widget = viewer.window.add_plugin_dock_widget("napari-mumatch", name)
    assert type(widget).__name__ == cls


# --------------------------------------------------------------------------- polish and responsiveness


@pytest.fixture(params=["direct", "plugin"])
def any_widget(request, make_napari_viewer, viewer_widget):
    """The widget made directly, or by napari from the manifest (which hands it proxied layers)."""
    if request.param == "direct":
        return viewer_widget
    viewer = make_napari_viewer()
    _, widget = viewer.window.add_plugin_dock_widget("napari-mumatch", "Match to reference")
    return viewer, widget


def names(layers):
    return [la.name for la in layers]


def test_target_selection_survives_unrelated_layer_changes(any_widget, meshes):
    viewer, widget = any_widget
    a, b, c = add_eggs(viewer, meshes)
    assert names(widget._targets.value) == ["egg1", "egg2"]
    widget._targets.value = [t for t in widget._targets.value if t.name == "egg2"]  # the user deselects egg1
    viewer.add_image(np.zeros((8, 8)), name="unrelated")
    viewer.layers.remove("unrelated")
    viewer.add_points(np.zeros((1, 3)), name="points")
    assert names(widget._targets.value) == ["egg2"] and widget._reference.value.name == "egg0"
    viewer.add_surface((meshes[1].vertices + 5, meshes[1].faces), name="d")  # a new surface: selected
    assert names(widget._targets.value) == ["egg2", "d"]
    viewer.layers.remove(c)
    assert names(widget._targets.value) == ["d"]
    widget.reset_choices()  # napari calls this too on layer events: idempotent
    assert names(widget._targets.value) == ["d"]
    widget._reference.value = widget._targets.value[0]  # the new reference leaves the targets, the old one joins them
    assert names(widget._targets.value) == ["egg0"]


def test_advanced_section_collapses_and_expands(viewer_widget, qtbot):
    viewer, widget = viewer_widget
    viewer.window.show()
    box = widget._collapsible
    content = box.content()
    assert type(box).__name__ == "QCollapsible" and widget._advanced.native.parent() is content
    qtbot.wait(50)
    assert not widget.advanced_visible and content.height() == 0  # collapsed by default
    widget.set_advanced_visible(True)
    qtbot.waitUntil(lambda: content.height() > 0.5 * widget._advanced.native.sizeHint().height(), timeout=3000)
    assert widget.advanced_visible and widget._k.native.isVisibleTo(widget.native)
    box.toggleButton().click()  # the user's click (animated)
    qtbot.waitUntil(lambda: content.height() == 0, timeout=3000)
    assert not widget.advanced_visible
    box.toggleButton().click()
    qtbot.waitUntil(lambda: content.height() > 0, timeout=3000)
    assert widget.advanced_visible
    assert box.toggleButton().toolTip() and box.toolTip()


def test_buttons_say_why_they_are_disabled(viewer_widget, meshes):
    viewer, widget = viewer_widget
    assert not widget._run_btn.enabled and "two Surface layers" in widget._run_btn.tooltip
    assert not widget._export_btn.enabled and "first" in widget._export_btn.tooltip
    add_eggs(viewer, meshes)
    assert widget._run_btn.enabled and "background" in widget._run_btn.tooltip


@pytest.mark.parametrize("use_process", [True, False])
def test_result_layers_are_computed_in_the_worker(viewer_widget, meshes, qtbot, monkeypatch, use_process):
    """The main thread only adds finished layers: the mean shape's arrays and the aligned shapes (GPA)
    are computed by the worker (by default in the widget's child interpreter, so never in this
    process; else on the worker thread), and the layers arrive one per event-loop turn."""
    import threading

    from napari_mumatch._widgets import match as match_module

    viewer, widget = viewer_widget
    widget.use_process = use_process
    add_eggs(viewer, meshes)
    widget._show_aligned.value = True
    threads = {}
    for name in ("mean_shape_layer_data", "aligned_shapes"):
        def spy(*a, _f=getattr(match_module, name), _n=name, **k):
            threads.setdefault(_n, set()).add(threading.get_ident())
            return _f(*a, **k)
        monkeypatch.setattr(match_module, name, spy)
    added = []
    original = widget._add_one
    monkeypatch.setattr(widget, "_add_one", lambda item: added.append(item) or original(item))
    run_widget(widget, qtbot)
    main = threading.main_thread().ident
    if use_process:
        assert threads == {}
    else:
        assert threads and all(main not in ids for ids in threads.values())
    assert len(added) == 4  # 3 aligned + the mean, each a finished (data, meta, kind) tuple
    (v, f, std), meta, kind = added[-1]
    assert kind == "surface" and isinstance(std, np.ndarray) and std.shape == (len(v),)
    np.testing.assert_allclose(std, widget.record.result.std)
    assert meta["contrast_limits"] == (0.0, pytest.approx(std.max()))


def test_legend_has_units_and_a_colorbar(viewer_widget, meshes, qtbot):
    from napari_mumatch._widgets.match import colorbar_rgba, legend_text

    viewer, widget = viewer_widget
    add_eggs(viewer, meshes)
    run_widget(widget, qtbot)
    layer = widget.mean_layer
    hi = layer.contrast_limits[1]
    assert widget._legend.value == legend_text(layer.contrast_limits, "pixel")
    assert f"{hi:.3g} (bright) pixel" in widget._legend.value
    pix = widget._colorbar.native.pixmap()
    assert pix is not None and not pix.isNull() and pix.width() > pix.height()
    bar = colorbar_rgba(layer.colormap, width=50, height=4)
    assert bar.shape == (4, 50, 4)
    np.testing.assert_array_equal(bar[0, 0, :3], np.round(255 * layer.colormap.map([0.0])[0, :3]))
    assert bar[0, -1, :3].sum() > bar[0, 0, :3].sum() + 300  # magma: dark to bright


def test_batch_path_equals_thread_path_and_resumes(meshes, config, tmp_path):
    """With a results folder the run goes through engine.batch: the same maps, kept on disk,
    and a second run recomputes nothing."""
    import json

    from napari_mumatch._widgets.match_batch import match_surfaces_batch
    from napari_mumatch.engine import batch

    _, plain = run_to_end(match_surfaces(meshes[0], meshes[1:], config))
    items, record = run_to_end(match_surfaces_batch(meshes[0], meshes[1:], config, tmp_path / "run"))
    assert [p.stage for p in items].count("preparing") == 3
    assert record.targets == plain.targets and record.reference == plain.reference
    for name in record.targets:
        np.testing.assert_array_equal(record.result.correspondences[name].input_map,
                                      plain.result.correspondences[name].input_map)
        assert record.result.correspondences[name].target_name == name
    np.testing.assert_allclose(record.result.std, plain.result.std)
    manifest = json.loads((tmp_path / "run" / "results" / "manifest.json").read_text())
    assert sorted(manifest["pairs"]) == ["egg0__egg1", "egg0__egg2"]
    assert all(e["status"] == "done" for e in manifest["pairs"].values())
    stamp = {p: (tmp_path / "run" / "results" / e["csv"]).stat().st_mtime_ns for p, e in manifest["pairs"].items()}
    items, again = run_to_end(match_surfaces_batch(meshes[0], meshes[1:], config, tmp_path / "run"))
    assert [p.stage for p in items] == ["matching"]  # nothing prepared or matched again
    assert {p: (tmp_path / "run" / "results" / e["csv"]).stat().st_mtime_ns
            for p, e in manifest["pairs"].items()} == stamp
    np.testing.assert_allclose(again.result.std, record.result.std)
    assert set(batch.load_results(tmp_path / "run" / "results")) == {"egg0__egg1", "egg0__egg2"}


def test_batch_path_refuses_colliding_names(config, tmp_path):
    from napari_mumatch._widgets.match_batch import match_surfaces_batch

    a, b = ellipsoid_mesh(AXES[0], 2, name="bud 1"), ellipsoid_mesh(AXES[1], 2, name="bud/1")
    with pytest.raises(MumatchError, match="file name"):
        run_to_end(match_surfaces_batch(a, [b], config, tmp_path))


def test_widget_with_results_folder_runs_the_batch_engine(viewer_widget, meshes, qtbot, tmp_path):
    import json

    viewer, widget = viewer_widget
    add_eggs(viewer, meshes)
    assert widget.results_folder is None  # empty by default: results in memory
    run_widget(widget, qtbot)
    in_memory = widget.record
    widget._results.value = str(tmp_path / "widget-run")
    assert widget.results_folder == tmp_path / "widget-run"
    run_widget(widget, qtbot)
    manifest = json.loads((tmp_path / "widget-run" / "results" / "manifest.json").read_text())
    assert {e["status"] for e in manifest["pairs"].values()} == {"done"} and len(manifest["pairs"]) == 2
    for name in ("egg1", "egg2"):
        np.testing.assert_array_equal(widget.record.result.correspondences[name].input_map,
                                      in_memory.result.correspondences[name].input_map)
    assert "mean shape (std, pixel)" in viewer.layers
