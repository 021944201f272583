"""Screenshots of the napari walkthrough (docs/napari.md), taken from a shown viewer.

Runs the walkthrough through the plugin's own widgets: the limb-bud sample,
"Surfaces from labels", "Match to reference" (the variance overlay and its
legend), the "Correspondence inspector" with its linked markers, and the export
(the folder dialog and the files written). Each step saves
``docs/images/napari_<step>.png`` (the window with its docks, from the public
``viewer.screenshot(canvas_only=False)``), downscaled and quantised to keep each
file small. Needs a display; headless::

    xvfb-run -a python docs/scripts/napari_screenshots.py [--n 2000] [--width 1100]

The preparation cache goes to a temporary folder, so every run computes afresh.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
IMAGES = ROOT / "docs" / "images"
sys.path.insert(0, str(ROOT / "src"))
PLUGIN = "napari-mumatch"


def register_plugin():
    """Make sure npe2 knows the plugin (also when it runs from src/ without an install)."""
    import npe2

    pm = npe2.PluginManager.instance()
    pm.discover()
    try:
        pm.get_manifest(PLUGIN)
    except KeyError:
        pm.register(npe2.PluginManifest.from_file(ROOT / "src" / "napari_mumatch" / "napari.yaml"))


def wait(ms: int = 300, until=None, timeout: float = 900.0):
    """Run the Qt event loop for ``ms`` milliseconds, or until ``until()`` is true."""
    from qtpy.QtCore import QEventLoop, QTimer

    deadline = time.perf_counter() + (timeout if until else ms / 1000)
    loop, timer = QEventLoop(), QTimer()
    timer.setInterval(20)
    timer.timeout.connect(lambda: (time.perf_counter() > deadline or (until is not None and until()))
                          and loop.quit())
    timer.start()
    loop.exec()
    timer.stop()
    if until is not None and not until():
        raise TimeoutError("the widget did not finish in time")


def save(image: np.ndarray, name: str, width: int) -> Path:
    """Downscale ``image`` (RGB[A]) to ``width`` pixels and save it as a 256-colour PNG."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(image[..., :3]))
    if img.width > width:
        img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    img = img.quantize(colors=192, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    path = IMAGES / f"napari_{name}.png"
    img.save(path, optimize=True)
    print(f"{path.relative_to(ROOT)}: {img.width}x{img.height}, {path.stat().st_size // 1024} KB")
    return path


def qimage_array(qimage) -> np.ndarray:
    """A QImage (e.g. ``widget.grab().toImage()``) as an (h, w, 4) uint8 RGBA array."""
    from qtpy.QtGui import QImage

    img = qimage.convertToFormat(QImage.Format.Format_RGBA8888)
    buf = img.constBits()
    buf.setsize(img.sizeInBytes())
    return np.frombuffer(buf, np.uint8).reshape(img.height(), img.bytesPerLine() // 4, 4)[:, :img.width()].copy()


def shot(viewer, name: str, width: int) -> Path:
    wait(400)
    return save(viewer.screenshot(canvas_only=False), name, width)


def same(a, b) -> bool:
    """Same layer (widgets made by napari see proxied layers, so ``is`` does not do)."""
    return getattr(a, "__wrapped__", a) is getattr(b, "__wrapped__", b)


# a view direction (z, y, x) in which the sample's 8 buds do not hide each other (searched over directions)
VIEW = ((-0.87, -0.24, -0.42), (0.0, -1.0, 0.0))


def camera(viewer):
    """The 3D camera (``viewer.scene.camera`` from napari 0.9, ``viewer.camera`` before)."""
    scene = getattr(viewer, "scene", None)
    return scene.camera if scene is not None and hasattr(scene, "camera") else viewer.camera


def frame_on(viewer, layers, view=None, fill: float = 0.8):
    """Point the 3D camera at ``layers`` (napari's reset_view also counts hidden layers)."""
    viewer.reset_view()
    cam = camera(viewer)
    if view is not None:
        cam.set_view_direction(*view)
    everything = np.asarray(viewer.layers.extent.world)[:, -3:]
    boxes = np.array([np.asarray(la.extent.world)[:, -3:] for la in layers])
    lo, hi = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
    cam.center = tuple((lo + hi) / 2)
    cam.zoom *= fill * float(np.ptp(everything, axis=0).max()) / float((hi - lo).max())


def only(viewer, keep):
    """Show only the layers for which ``keep(layer)`` is true."""
    for layer in viewer.layers:
        layer.visible = bool(keep(layer))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="vertices per surface (widgets' N)")
    ap.add_argument("--width", type=int, default=1100, help="width of the saved PNGs in pixels")
    args = ap.parse_args()
    import napari

    from napari_mumatch._widgets.match import export_results
    from napari_mumatch.engine.config import Config

    register_plugin()
    IMAGES.mkdir(parents=True, exist_ok=True)
    viewer = napari.Viewer(title="napari-mumatch walkthrough", show=True)
    viewer.window._qt_window.resize(1500, 950)  # the window size: no public API for it
    wait(500)

    # 1. the sample
    viewer.open_sample(PLUGIN, "limb_buds")
    labels = viewer.layers["limb buds"]
    viewer.dims.ndisplay = 3
    frame_on(viewer, [labels], VIEW, fill=1.0)
    shot(viewer, "1_sample", args.width)

    # 2. Surfaces from labels
    _, groom = viewer.window.add_plugin_dock_widget(PLUGIN, "Surfaces from labels")
    groom._n.value = args.n
    groom.run()
    wait(until=lambda: not groom.running)
    labels.visible = False  # (drawn opaque in 3D, the labels would hide the surfaces they overlay)
    for layer in viewer.layers:
        if layer.name.startswith("limb buds label"):
            layer.colormap, layer.shading = "cyan", "smooth"
    viewer.layers.selection.active = viewer.layers[-1]
    frame_on(viewer, [labels], VIEW, fill=1.0)
    shot(viewer, "2_surfaces", args.width)

    # 3. Match to reference
    _, match = viewer.window.add_plugin_dock_widget(PLUGIN, "Match to reference")
    match.base_config = Config().replace("cache", folder=tempfile.mkdtemp(prefix="mumatch-docs-"), enabled=True)
    match._n.value = args.n
    match.set_advanced_visible(True)
    t0 = time.perf_counter()
    match.run()
    wait(until=lambda: not match.running)
    print(f"matched in {time.perf_counter() - t0:.1f} s: {match._status.value}; mean layer: {match.mean_layer}")
    ref = viewer.layers[match.record.reference]
    only(viewer, lambda la: la is ref or same(la, match.mean_layer))
    ref.colormap = "gray"
    viewer.layers.selection.active = viewer.layers[match.mean_layer.name]
    frame_on(viewer, [ref, match.mean_layer], ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)))  # down z: side by side
    shot(viewer, "3_match", args.width)

    # 4. the variance overlay alone, with its legend (the cursor value shows in the status bar)
    match.set_advanced_visible(False)
    only(viewer, lambda la: same(la, match.mean_layer))
    match.mean_layer.shading = "smooth"
    frame_on(viewer, [match.mean_layer], ((-0.8, 0.3, 0.5), (0.0, -1.0, 0.0)), fill=0.7)
    shot(viewer, "4_variance", args.width)

    # 5. the inspector with linked markers and the transferred colours
    _, insp = viewer.window.add_plugin_dock_widget(PLUGIN, "Correspondence inspector")
    insp.reset_choices()
    target = match.record.targets[0]
    only(viewer, lambda la: False)
    insp.show_pair(match.record.key, target)
    insp._colour.value = True
    frame_on(viewer, [insp.source_layer, insp.target_layer], ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)))
    wait(300)
    # a reference vertex whose marker and corresponding marker both face the viewer
    src, tgt = insp.source_vertices, insp.target_vertices
    toward = -np.asarray(camera(viewer).view_direction)[-3:]
    imap = insp.correspondence.input_map
    score = ((src - src.mean(0)) @ toward / np.ptp(src, 0).max()
             + (tgt[imap] - tgt.mean(0)) @ toward / np.ptp(tgt, 0).max())
    insp.update_markers(int(np.argmax(score)), "source")
    wait(300)
    frame_on(viewer, [insp.source_layer, insp.target_layer], ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)), fill=1.5)
    shot(viewer, "5_inspector", args.width)

    # 6. export: the folder dialog (grabbed while open, not run modally), then the files written
    from qtpy.QtWidgets import QFileDialog

    out = Path(tempfile.mkdtemp(prefix="mumatch-export-"))
    dialog = QFileDialog(viewer.window._qt_window, "Export correspondences to folder", str(out))
    dialog.setFileMode(QFileDialog.FileMode.Directory)
    dialog.setOption(QFileDialog.Option.DontUseNativeDialog, True)
    dialog.resize(900, 520)
    dialog.show()
    wait(500)
    save(qimage_array(dialog.grab().toImage()), "6_export_dialog", 900)
    dialog.close()
    written = export_results(match.record, out)
    from napari.utils.notifications import show_info

    show_info(f"wrote {len(written)} file(s) to {out}.")
    print("exported:", ", ".join(p.name for p in written))
    first_csv = next(p for p in written if p.suffix == ".csv")
    print(f"{first_csv.name} (first lines):")
    print("".join(first_csv.read_text().splitlines(keepends=True)[:4]))
    viewer.close()


if __name__ == "__main__":
    main()
