"""The npe2 manifest: it validates, every command imports, and its contributions work in napari."""

from __future__ import annotations

import numpy as np
import pytest

npe2 = pytest.importorskip("npe2")
pytest.importorskip("napari")

from npe2.manifest.utils import import_python_name  # noqa: E402

from .conftest import MANIFEST  # noqa: E402


@pytest.fixture(scope="module")
def manifest():
    return npe2.PluginManifest.from_file(MANIFEST)


def test_manifest_validates_and_commands_import(manifest):
    assert manifest.name == "napari-mumatch"
    manifest.validate_imports()
    for cmd in manifest.contributions.commands:
        assert callable(import_python_name(cmd.python_name)), cmd.id


def test_contributions_point_at_declared_commands(manifest):
    c = manifest.contributions
    ids = {cmd.id for cmd in c.commands}
    [reader] = c.readers
    [writer] = c.writers
    assert {reader.command, writer.command} | {w.command for w in c.widgets} <= ids
    assert len(c.widgets) == 5
    assert {s.command for s in c.sample_data} <= ids
    assert sorted(reader.filename_patterns) == sorted(f"*{s}" for s in (".ply", ".obj", ".off", ".stl", ".vtk", ".vtp"))
    assert [str(t) for t in writer.layer_types] == ["surface"] and writer.filename_extensions == [".ply", ".obj"]


def test_menus_are_contributable(manifest):
    from napari._app_model.constants._menus import is_menu_contributable

    assert manifest.contributions.menus
    for menu_id, items in manifest.contributions.menus.items():
        assert is_menu_contributable(menu_id), menu_id
        assert all(item.command == "napari-mumatch.groom_widget" for item in items)


@pytest.mark.parametrize("key, make", [("limb_buds", "limb_bud_volume"), ("cells", "cell_volume")])
def test_sample_data_opens_with_spacing_as_scale(make_napari_viewer, key, make):
    from napari_mumatch.engine import samples

    expected, spacing, _ = getattr(samples, make)(seed=0)
    viewer = make_napari_viewer()
    [layer] = viewer.open_sample("napari-mumatch", key)
    assert layer._type_string == "labels"
    np.testing.assert_allclose(layer.scale, spacing)
    np.testing.assert_array_equal(layer.data, expected)


def test_widget_opens_from_plugin_menu(make_napari_viewer):
    from napari_mumatch._widgets.groom import GroomWidget

    viewer = make_napari_viewer()
    dock, widget = viewer.window.add_plugin_dock_widget("napari-mumatch", "Surfaces from labels")
    assert isinstance(widget, GroomWidget)
