"""The README's test command is what CI runs; the engine stays free of GUI imports."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    test_cmd = blocks[1].strip()
    assert "pytest" in test_cmd
    assert test_cmd in (ROOT / ".ci" / "run").read_text()


def test_engine_never_imports_gui_code():
    bad = re.compile(r"^\s*(import|from)\s+(napari|qtpy|PyQt5|PyQt6|PySide2|PySide6|magicgui)\b", re.M)
    offenders = [p.name for p in (ROOT / "src" / "napari_mumatch" / "engine").glob("*.py") if bad.search(p.read_text())]
    assert offenders == []


def test_no_pickle_loading_in_the_package():
    """No file the package reads is unpickled. The one exception is the widgets' own child
    interpreter (``_widgets/_process.py``), whose messages travel over a local socket that
    both ends open with a random authentication key (multiprocessing.connection)."""
    src = ROOT / "src" / "napari_mumatch"
    child = src / "_widgets" / "_process.py"
    for p in src.rglob("*.py"):
        text = p.read_text()
        assert "allow_pickle=True" not in text, p
        assert "yaml.load(" not in text, p
        if p != child:
            assert "import pickle" not in text, p
    text = child.read_text()
    assert "pickle.load(" not in text  # no file; the only loads is of bytes it has just dumped itself
    assert text.count("pickle.loads(") == text.count("pickle.loads(pickle.dumps(") == 1
    assert text.count("authkey=key") >= 2 and "secrets.token_bytes(32)" in text  # listener and client
