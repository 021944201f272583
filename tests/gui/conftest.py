"""GUI tests: napari + Qt, headless through pytest-xvfb. Skipped when napari/Qt are missing."""

from __future__ import annotations

from pathlib import Path

import pytest

MANIFEST = Path(__file__).resolve().parents[2] / "src" / "napari_mumatch" / "napari.yaml"


def pytest_collection_modifyitems(items):
    for item in items:
        if "tests/gui/" in item.nodeid.replace("\\", "/"):
            item.add_marker(pytest.mark.gui)


@pytest.fixture(scope="session", autouse=True)
def mumatch_plugin():
    """Make sure npe2 knows the plugin, also when it runs from src/ without `pip install -e`."""
    npe2 = pytest.importorskip("npe2")
    pm = npe2.PluginManager.instance()
    pm.discover()
    try:
        pm.get_manifest("napari-mumatch")
    except KeyError:
        pm.register(npe2.PluginManifest.from_file(MANIFEST))
    return pm.get_manifest("napari-mumatch")


def run_to_end(gen):
    """Iterate a generator; return (yielded items, return value)."""
    items = []
    while True:
        try:
            items.append(next(gen))
        except StopIteration as stop:
            return items, stop.value
