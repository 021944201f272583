import os
import subprocess
import sys

import numpy as np

from napari_mumatch.engine.cache import Cache, content_key, default_cache_dir


def test_key_depends_on_content_and_params():
    a = {"v": np.arange(6.0)}
    k = content_key(a, {"n": 1})
    assert k == content_key({"v": np.arange(6.0)}, {"n": 1})
    assert k != content_key({"v": np.arange(6.0) + 1e-9}, {"n": 1})
    assert k != content_key(a, {"n": 2})
    assert k != content_key({"v": np.arange(6.0).astype(np.float32)}, {"n": 1})


def test_round_trip_and_corruption_is_detected(tmp_path):
    cache = Cache(tmp_path)
    arrays = {"x": np.random.default_rng(0).random((5, 3)), "s": np.str_("hello")}
    cache.save("ab12", arrays)
    back = cache.load("ab12")
    np.testing.assert_array_equal(back["x"], arrays["x"])
    assert str(back["s"]) == "hello"
    path = cache.path("ab12")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    assert cache.load("ab12") is None
    assert not path.exists()  # the bad entry was dropped
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"truncated")
    assert cache.load("ab12") is None


def test_disabled_cache_never_hits(tmp_path):
    cache = Cache(tmp_path, enabled=False)
    cache.save("k", {"a": np.zeros(2)})
    assert cache.load("k") is None


def test_env_var_sets_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("MUMATCH_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"


def test_concurrent_writers_do_not_corrupt(tmp_path):
    script = (
        "import sys, numpy as np\n"
        "from napari_mumatch.engine.cache import Cache\n"
        "c = Cache(sys.argv[1])\n"
        "a = {'x': np.arange(200000.0)}\n"
        "for i in range(20):\n"
        "    c.save('samekey', a)\n"
        "    got = c.load('samekey')\n"
        "    assert got is not None and got['x'][-1] == 199999.0\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    procs = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], env=env) for _ in range(3)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0]
    assert Cache(tmp_path).load("samekey") is not None
    assert not list(tmp_path.rglob("*.part*"))
