"""'Shape analysis' and 'Morph' widgets on a synthetic matched collection with a planted group difference.

The collection is built without running the matcher: ellipsoids deformed at random
and moved by random similarities, with the identity correspondence (vertex v of
every specimen is vertex v of the reference), assembled by the engine's
``collection.analyse`` into the record the match widget would store. Group "mut"
carries an outward bump of known size around vertex ``BUMP``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("napari")
pytest.importorskip("magicgui")

from napari_mumatch._widgets import match as match_mod  # noqa: E402
from napari_mumatch._widgets.analysis import (  # noqa: E402
    MAX_SLIDERS,
    AnalysisWidget,
    analyse_record,
    combined_mode_shape,
    groups_from_pattern,
)
from napari_mumatch._widgets.match import MatchRecord, aligned_shapes  # noqa: E402
from napari_mumatch._widgets.morph import MorphWidget, frame_vertices, morph_pair, time_surface_data  # noqa: E402
from napari_mumatch.engine.errors import MumatchError  # noqa: E402
from napari_mumatch.engine.samples import ellipsoid_mesh  # noqa: E402
from napari_mumatch.engine import statistics as st  # noqa: E402

from .conftest import run_to_end

BUMP = 0
PERMS = 199
N_PER_GROUP = 6
SUBDIVISIONS = 2  # 162 vertices: enough to place the bump, small enough for a fast morph


def synthetic_record(seed: int = 0, bump: float = 0.15) -> MatchRecord:
    from scipy.spatial.transform import Rotation

    from napari_mumatch.engine.collection import analyse
    from napari_mumatch.engine.config import Config
    from napari_mumatch.engine.mesh import Mesh

    base = ellipsoid_mesh((1.0, 0.7, 0.5), SUBDIVISIONS)
    V, F = base.vertices, base.faces
    rng = np.random.default_rng(seed)
    u = V / np.linalg.norm(V, axis=1, keepdims=True)
    bump_field = np.exp(-np.sum((u - u[BUMP]) ** 2, axis=1) / (2 * 0.3**2))
    names = [f"{g}_{i:02d}" for g in ("wt", "mut") for i in range(N_PER_GROUP)]
    shapes = {}
    for name in names:
        c = rng.normal(size=3)
        radial = 1 + 0.03 * (c[0] * u[:, 0] * u[:, 1] + c[1] * u[:, 2] ** 2 + c[2] * u[:, 0])
        if name.startswith("mut"):
            radial = radial + bump * bump_field
        R = Rotation.random(random_state=rng).as_matrix()
        shapes[name] = (V * radial[:, None]) @ R * rng.uniform(5, 20) + rng.uniform(-50, 50, 3)
    prepared = {n: SimpleNamespace(name=n, vertices=x, faces=F, n_vertices=len(x)) for n, x in shapes.items()}
    ref = prepared.pop(names[0])
    corrs = {n: SimpleNamespace(p2p=np.arange(len(V)), reflected=False) for n in prepared}
    result = analyse(ref, prepared, corrs)
    return MatchRecord(result, {n: Mesh(x, F, name=n) for n, x in shapes.items()}, Config())


@pytest.fixture(scope="module")
def record():
    return synthetic_record()


@pytest.fixture
def records(record):
    """The match widget's registry holding only ``record`` (restored afterwards)."""
    saved = dict(match_mod.RECORDS)
    match_mod.RECORDS.clear()
    match_mod.RECORDS[record.key] = record
    yield match_mod.RECORDS
    match_mod.RECORDS.clear()
    match_mod.RECORDS.update(saved)


def groups_of(names):
    return [n.split("_")[0] for n in names]


# --------------------------------------------------------------------------- model


def test_groups_from_pattern():
    names = ["wt_01", "mut_02", "wt-3"]
    assert groups_from_pattern(names, r"^([a-z]+)") == ["wt", "mut", "wt"]
    assert groups_from_pattern(names, r"mut|wt") == ["wt", "mut", "wt"]
    with pytest.raises(MumatchError, match="'wt-3' does not match"):
        groups_from_pattern(names, r"_(\d+)")
    with pytest.raises(MumatchError, match="not a regular expression"):
        groups_from_pattern(names, "(")


def test_analysis_finds_planted_difference_where_planted(record):
    groups = groups_of(record.result.names)
    _, a = run_to_end(analyse_record(record.result, groups, PERMS, seed=1, pair=("wt", "mut")))
    assert a.anova["p_value"] <= 2 / (PERMS + 1) and a.anova["F"] > 1
    direction = a.mean / np.linalg.norm(a.mean, axis=1, keepdims=True)
    for values in (a.difference["length"], a.difference["signed normal"]):
        assert np.linalg.norm(direction[np.argmax(values)] - direction[BUMP]) < 0.3  # peaks at the bump
    assert a.difference["signed normal"][BUMP] > 0  # the bump bulges outwards in "mut"
    _, none = run_to_end(analyse_record(synthetic_record(bump=0.0).result, groups, PERMS, seed=1))
    assert none.anova["p_value"] > 0.05  # no planted difference (this seed)


def test_one_group_runs_gpa_and_pca_only(record):
    _, a = run_to_end(analyse_record(record.result, ["all"] * len(record.result.names)))
    assert a.anova is None and not a.difference and len(a.pca.stds) == len(record.result.names) - 1


def test_time_surface_data_stacks_frames():
    frames = np.arange(2 * 4 * 3, dtype=float).reshape(2, 4, 3)
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    v, f = time_surface_data(frames, faces)
    assert v.shape == (8, 4) and np.array_equal(v[:, 0], [0, 0, 0, 0, 1, 1, 1, 1])
    assert np.array_equal(f, [[0, 1, 2], [1, 2, 3], [4, 5, 6], [5, 6, 7]])
    np.testing.assert_array_equal(frame_vertices(v, 4, 1), frames[1])


# --------------------------------------------------------------------------- widgets
#
# The widgets run here are opened as napari opens them from the Plugins menu
# (``add_plugin_dock_widget``): they get napari's proxied viewer, and every layer read
# through it is a new proxy object (``is`` between two reads of one layer is False).
# Private attribute access through the proxy (napari's FutureWarning) fails these tests.
# Constructing the widgets directly is covered by test_buttons_need_match_results.

NO_PRIVATE_ACCESS = pytest.mark.filterwarnings("error:Private attribute access:FutureWarning")
WIDGET_PERMS = 99  # the widget's test equals the engine's for the same permutations: any number will do


def plugin_widget(viewer, name: str, cls: str):
    _, widget = viewer.window.add_plugin_dock_widget("napari-mumatch", name)
    assert type(widget).__name__ == cls
    assert type(widget._viewer).__name__ == "PublicOnlyProxy"  # what a Plugins-menu widget gets
    return widget


def test_buttons_need_match_results(make_napari_viewer, records, record):
    records.clear()
    viewer = make_napari_viewer()
    widget, morph = AnalysisWidget(viewer), MorphWidget(viewer)
    assert not widget._run_btn.enabled and not widget._pattern_btn.enabled and not morph._run_btn.enabled
    assert all(w.tooltip for w in widget) and all(w.tooltip for w in morph)
    records[record.key] = record  # the match widget adds its mean layer after storing the record
    viewer.add_surface((record.result.mean, record.result.faces), metadata={"mumatch_mean_of": record.key})
    assert widget.record is record and widget._run_btn.enabled and morph._run_btn.enabled
    assert widget.groups() == ["all"] * len(record.result.names)
    widget.set_groups(groups_of(record.result.names))
    again = MatchRecord(record.result, record.inputs, record.config)  # e.g. the match re-run
    records[again.key] = again
    widget.use_latest()
    assert widget.record is again and widget.groups() == groups_of(record.result.names)  # groups kept


@NO_PRIVATE_ACCESS
def test_widget_analysis_equals_engine(make_napari_viewer, records, record, qtbot, monkeypatch):
    viewer = make_napari_viewer()
    widget = plugin_widget(viewer, "Shape analysis", "AnalysisWidget")
    widget._perms.value, widget._seed.value = WIDGET_PERMS, 3
    assert widget.record is record

    # a bad pattern is a one-line notification and changes nothing
    errors = []
    monkeypatch.setattr("napari.utils.notifications.show_error", errors.append)
    widget._pattern.value = "("
    widget.apply_pattern()
    assert len(errors) == 1 and "\n" not in errors[0] and widget.groups() == ["all"] * 12

    widget._pattern.value = r"^(wt|mut)_"
    widget.apply_pattern()
    groups = groups_of(record.result.names)
    assert widget.groups() == groups
    widget._group_a.value, widget._group_b.value = "wt", "mut"
    widget.run()
    assert widget.running and not widget._run_btn.enabled
    qtbot.waitUntil(lambda: not widget.running, timeout=20000)

    aligned = aligned_shapes(record.result)
    expected = st.procrustes_anova(aligned, groups, n_permutations=WIDGET_PERMS, seed=3)
    got = widget.analysis.anova
    assert got["F"] == pytest.approx(expected["F"]) and got["p_value"] == expected["p_value"]
    assert got["R2"] == pytest.approx(expected["R2"])
    assert f"F = {expected['F']:.3g}" in widget._anova.value and f"p = {expected['p_value']:.3g}" in widget._anova.value

    pca = st.pca_modes(aligned)
    variance = viewer.layers["analysis: variance (std)"]
    np.testing.assert_allclose(variance.vertices, pca.mean)
    assert variance.vertex_values.max() > 0

    length, signed = st.mean_difference_map(aligned, groups, "wt", "mut",
                                            normals=st.vertex_normals(pca.mean, record.result.faces))
    diff = viewer.layers["analysis: difference mut - wt"]
    np.testing.assert_allclose(diff.vertex_values, signed)
    assert diff.contrast_limits[0] == pytest.approx(-diff.contrast_limits[1])  # diverging, centred on 0
    widget._kind.value = "length"
    np.testing.assert_allclose(diff.vertex_values, length)
    assert diff.contrast_limits[0] == 0

    # mode sliders: one per mode, moving the mode layer to the engine's mode shape
    assert len(widget._sliders) == min(len(record.result.names) - 1, MAX_SLIDERS)
    mode = viewer.layers["analysis: mode shape"]
    np.testing.assert_allclose(mode.vertices, pca.mean)
    widget._sliders[1].value = 2.0
    target = st.mode_shape(pca.mean, pca.modes, pca.stds, 1, 2.0)
    qtbot.waitUntil(lambda: np.allclose(mode.vertices, target, atol=1e-9), timeout=2000)
    widget._sliders[0].value = -1.5
    both = target + st.mode_shape(pca.mean, pca.modes, pca.stds, 0, -1.5) - pca.mean
    qtbot.waitUntil(lambda: np.allclose(mode.vertices, both, atol=1e-9), timeout=2000)
    np.testing.assert_allclose(combined_mode_shape(widget.analysis.pca, [-1.5, 2.0]), both)

    # a second run replaces the analysis layers (found again through the proxy), and the new ones follow
    # the sliders and the kind
    widget._kind.value = "signed normal"
    widget.run()
    qtbot.waitUntil(lambda: not widget.running, timeout=20000)
    ours = [la for la in viewer.layers if la.name.startswith("analysis: ")]
    assert len(ours) == 3 and all(la.metadata["mumatch_analysis"] == record.key for la in ours)
    mode = viewer.layers["analysis: mode shape"]
    np.testing.assert_allclose(mode.vertices, pca.mean)
    widget._sliders[0].value = 1.0
    qtbot.waitUntil(lambda: np.allclose(mode.vertices, st.mode_shape(pca.mean, pca.modes, pca.stds, 0, 1.0),
                                        atol=1e-9), timeout=2000)
    widget._kind.value = "length"
    np.testing.assert_allclose(viewer.layers["analysis: difference mut - wt"].vertex_values, length)


@NO_PRIVATE_ACCESS
def test_morph_layer_scrubs_from_source_to_aligned_target(make_napari_viewer, records, record, qtbot, tmp_path,
                                                          monkeypatch):
    from napari_mumatch.engine.morph import morph, rigid_align

    viewer = make_napari_viewer()
    ref = record.inputs[record.reference]
    viewer.add_surface((ref.vertices, ref.faces), name=record.reference)
    widget = plugin_widget(viewer, "Morph", "MorphWidget")
    assert widget._source.value == "wt_00" and widget._target.value == "mut_05"

    # the same surface twice is a one-line notification and adds nothing
    errors = []
    monkeypatch.setattr("napari.utils.notifications.show_error", errors.append)
    widget._target.value = widget._source.value
    widget.run()
    qtbot.waitUntil(lambda: not widget.running, timeout=20000)
    assert len(errors) == 1 and "same surface" in errors[0] and widget.layer is None

    widget._target.value = "mut_02"
    widget._steps.value = 4
    widget.run()
    qtbot.waitUntil(lambda: not widget.running, timeout=20000)
    layer = viewer.layers["morph wt_00 -> mut_02"]
    V = record.result.corresponded
    names = record.result.names
    src, tgt = V[names.index("wt_00")], V[names.index("mut_02")]
    N = len(src)
    assert layer.vertices.shape == (5 * N, 4) and layer.ndim == 4 and viewer.dims.nsteps[0] == 5
    np.testing.assert_allclose(frame_vertices(layer.vertices, N, 0), src)
    np.testing.assert_allclose(frame_vertices(layer.vertices, N, 4), rigid_align(tgt, src), atol=1e-9)
    np.testing.assert_allclose(frame_vertices(layer.vertices, N, 2), morph(src, tgt, record.result.faces, 4)[2])
    viewer.dims.set_current_step(0, 2)  # napari draws the faces of one frame only (documented private view)
    assert len(layer._view_faces) == len(record.result.faces)
    np.testing.assert_allclose(layer._view_vertices, frame_vertices(layer.vertices, N, 2)[:, -3:])
    iio = pytest.importorskip("imageio.v3")
    assert widget._gif_btn.enabled  # the morph layer is found in the viewer through the proxy
    viewer.layers[record.reference].visible = False
    viewer.window.show()
    viewer.window.resize(480, 360)  # the GIF needs distinct frames, not a big canvas (software GL)
    viewer.reset_view()
    path = widget.save_gif(tmp_path / "morph.gif")
    assert iio.imread(path, index=None).shape[0] == 5  # distinct frames (GIF writers merge equal ones)
    assert viewer.dims.current_step[0] == 2  # the time slider is put back
    with pytest.raises(MumatchError, match="already exists"):
        widget.save_gif(path)


def test_morph_pair_rejects_unknown_names(record):
    with pytest.raises(MumatchError, match="not a surface"):
        run_to_end(morph_pair(record.result, "wt_00", "nobody"))
