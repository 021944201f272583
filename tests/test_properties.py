"""Property-based tests: bad input gives our own one-line error or a valid result, never anything else.

Over random small meshes (degenerate, out-of-range, NaN, any index dtype), random
label volumes (2D, 3D, 4D, empty, all one, blobs, any dtype, anisotropic
spacing) and random or mutated files of every reader format, :func:`read_mesh`,
grooming (:func:`groom_labels`, :func:`groom_to_folder`) and :func:`prepare`
either return a valid result or raise a :class:`MumatchError` with a non-empty
one-line message. Any other exception fails the test; a hang ends the run with
a traceback (``faulthandler``), so CI never stalls.

Profiles: ``HYPOTHESIS_PROFILE=ci`` (default: 30 examples per test,
derandomized, so CI is deterministic and the file takes well under a minute)
or ``HYPOTHESIS_PROFILE=long`` (1000 random examples per test).
"""

from __future__ import annotations

import contextlib
import faulthandler
import functools
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.errors import MumatchError
from napari_mumatch.engine.grooming import groom_labels, smoothing_sigma
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.mesh_io import read_mesh
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.samples import sphere_mesh
from napari_mumatch.engine.workflows import groom_to_folder

_COMMON = dict(database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                     HealthCheck.filter_too_much])
settings.register_profile("ci", max_examples=30, deadline=20_000, derandomize=True, **_COMMON)
settings.register_profile("long", max_examples=1000, deadline=60_000, derandomize=False, **_COMMON)
PROFILE = settings.get_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
HANG_SECONDS = 120  # one example taking longer than this is a hang: dump tracebacks and stop

INDEX_DTYPES = [np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64, np.float64]
LABEL_DTYPES = [np.uint8, np.uint16, np.uint32, np.int16, np.int32, np.int64, np.float32, np.float64, bool]
FORMATS = ("ply", "ply-binary", "obj", "off", "stl", "vtk")


@contextlib.contextmanager
def no_hang(seconds: float = HANG_SECONDS):
    """Kill the test process with every thread's traceback if the body runs longer than ``seconds``."""
    faulthandler.dump_traceback_later(seconds, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def ours_or_result(fn, *args, **kwargs):
    """``fn(...)``'s result, or the :class:`MumatchError` it raised (checked to be one non-empty line)."""
    with no_hang():
        try:
            return fn(*args, **kwargs)
        except MumatchError as exc:
            msg = str(exc)
            assert msg.strip() and "\n" not in msg, f"bad message {msg!r}"
            return exc


def assert_valid_mesh(mesh: Mesh):
    v, f = mesh.vertices, mesh.faces
    assert v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3 and len(v) > 0
    assert f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3 and len(f) > 0
    assert np.isfinite(v).all()
    assert f.min() >= 0 and f.max() < len(v)


# --- strategies -----------------------------------------------------------------------------------


def _cast_index(faces: np.ndarray, dtype) -> np.ndarray:
    with np.errstate(all="ignore"):
        return faces.astype(dtype)  # negative values wrap for unsigned types, as a careless writer would


@st.composite
def mesh_arrays(draw):
    """(vertices, faces, clean) of a small mesh: random, or a sphere with defects (clean: none)."""
    dtype = draw(st.sampled_from(INDEX_DTYPES))
    if draw(st.booleans()):
        n = draw(st.integers(0, 24))
        coords = st.floats(allow_nan=True, allow_infinity=True, width=64) if draw(st.booleans()) else \
            st.floats(-10, 10, width=64)
        v = draw(hnp.arrays(np.float64, (n, 3), elements=coords))
        m = draw(st.integers(0, 30))
        f = draw(hnp.arrays(np.int64, (m, 3), elements=st.integers(-2, n + 2)))
        return v, _cast_index(f, dtype), False
    sph = sphere_mesh(draw(st.integers(1, 2)))
    v, f = sph.vertices.copy(), sph.faces.copy()
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    v *= draw(st.sampled_from([1.0, 1e-9, 1e9, 3.0]))
    noise = draw(st.sampled_from([0.0, 0.01, 0.3]))
    v += rng.normal(0, noise, v.shape) * np.abs(v).max()
    defects = draw(st.sets(st.sampled_from(
        ["nan", "out_of_range", "degenerate", "holes", "flip", "duplicate_faces", "component", "unused", "flat",
         "collapse", "one_face", "duplicate_vertices"])))
    if "holes" in defects:
        f = f[rng.random(len(f)) > 0.3]
    if "degenerate" in defects:
        i = rng.integers(0, len(f), max(1, len(f) // 10))
        f[i, 1] = f[i, 0]
    if "flip" in defects:
        i = rng.random(len(f)) < 0.3
        f[i] = f[i][:, ::-1]
    if "duplicate_faces" in defects:
        f = np.concatenate([f, f[: len(f) // 4]])
    if "component" in defects:
        tet = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.2 + 5.0
        f = np.concatenate([f, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]) + len(v)])
        v = np.concatenate([v, tet])
    if "duplicate_vertices" in defects:  # split the mesh into triangle soup (STL-like)
        v, f = v[f.ravel()], np.arange(f.size).reshape(-1, 3)
    if "unused" in defects:
        v = np.concatenate([v, rng.normal(size=(5, 3))])
    if "flat" in defects:
        v[:, 2] = 0.0
    if "collapse" in defects:
        v[:] = v[0]
    if "one_face" in defects:
        f = f[:1]
    if "nan" in defects:
        v[rng.integers(0, len(v))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    if "out_of_range" in defects and len(f):
        f[rng.integers(0, len(f)), rng.integers(0, 3)] = draw(st.sampled_from([-1, len(v), 2**31 + 5]))
    cast = _cast_index(f, dtype)
    lossless = np.array_equal(cast.astype(np.int64), f)  # int8 cannot number 162 vertices
    return v, cast, not defects and noise < 0.1 and lossless


def _is_valid_input(v, f) -> bool:
    f = np.asarray(f)
    return (len(v) > 0 and len(f) > 0 and np.isfinite(v).all() and np.all(f == np.round(f))
            and f.min() >= 0 and f.max() < len(v))


@st.composite
def label_volumes(draw):
    """(array, spacing): label images of many kinds, some of them not usable."""
    kind = draw(st.sampled_from(["random", "blobs", "blobs", "empty", "all_one", "2d", "4d", "1d"]))
    dtype = draw(st.sampled_from(LABEL_DTYPES))
    shape = tuple(draw(st.lists(st.integers(1, 10), min_size=3, max_size=3)))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    if kind == "random":
        a = rng.integers(0, draw(st.integers(1, 4)), shape)
    elif kind == "blobs":
        shape = tuple(draw(st.lists(st.integers(6, 14), min_size=3, max_size=3)))
        a = np.zeros(shape, np.int64)
        grid = np.indices(shape).transpose(1, 2, 3, 0)
        for lab in range(1, draw(st.integers(1, 3)) + 1):
            c = rng.uniform(0, shape)
            r = rng.uniform(1.0, 4.0, 3)
            a[(((grid - c) / r) ** 2).sum(-1) <= 1.0] = lab
        if draw(st.booleans()):
            a[a > 0] *= draw(st.sampled_from([1, 7, 300, 70000]))  # sparse, large label values
    elif kind == "empty":
        a = np.zeros(shape, np.int64)
    elif kind == "all_one":
        a = np.ones(shape, np.int64)
    elif kind == "2d":
        a = rng.integers(0, 3, shape[:2])
    elif kind == "4d":
        a = rng.integers(0, 3, (draw(st.integers(1, 2)),) + shape)
    else:
        a = rng.integers(0, 3, shape[:1])
    if dtype is bool:
        a = a > 0
    elif np.dtype(dtype).kind == "u" or np.dtype(dtype).kind == "i":
        info = np.iinfo(dtype)
        a = np.where(a > info.max, info.max, a).astype(dtype)
    else:
        a = a.astype(dtype)
        if draw(st.booleans()) and a.size:
            a.flat[0] = draw(st.sampled_from([0.5, np.nan, np.inf]))
    if np.dtype(a.dtype).kind == "i" and a.size and draw(st.integers(0, 9)) == 0:
        a.flat[-1] = -1
    spacing = draw(st.one_of(
        st.tuples(*[st.floats(0.05, 5.0)] * 3),
        st.sampled_from([(1.0, 1.0, 1.0), (4.0, 0.5, 0.5), (0.0, 1.0, 1.0), (-1.0, 1.0, 1.0), (1.0, 1.0)]),
    ))
    return a, spacing


def _write(fmt: str, path: Path, v: np.ndarray, f: np.ndarray) -> Path:
    """Write arrays as a mesh file by hand (so NaN and bad indices reach the reader as they are)."""
    f = np.asarray(f)
    if fmt == "off":
        lines = ["OFF", f"{len(v)} {len(f)} 0"] + [" ".join(map(repr, p)) for p in v.tolist()]
        lines += ["3 " + " ".join(str(int(i)) for i in t) for t in f.tolist()]
    elif fmt == "obj":
        lines = ["v " + " ".join(map(repr, p)) for p in v.tolist()]
        lines += ["f " + " ".join(str(int(i) + 1) for i in t) for t in f.tolist()]
    elif fmt in ("ply", "ply-binary"):
        binary = fmt == "ply-binary"
        head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", f"element vertex {len(v)}",
                "property double x", "property double y", "property double z", f"element face {len(f)}",
                "property list uchar int vertex_indices", "end_header"]
        if binary:
            tri = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", 3)])
            tri["n"] = 3
            with np.errstate(all="ignore"):
                tri["i"] = f.astype(np.int64).astype("<i4")
            path.write_bytes(("\n".join(head) + "\n").encode() + v.astype("<f8").tobytes() + tri.tobytes())
            return path
        lines = head + [" ".join(map(repr, p)) for p in v.tolist()]
        lines += ["3 " + " ".join(str(int(i)) for i in t) for t in f.tolist()]
    elif fmt == "stl":  # no indices in STL: write the corners (clipped into range) of each face
        idx = np.clip(f.astype(np.int64), 0, max(len(v) - 1, 0)) if len(v) else np.zeros((0, 3), np.int64)
        lines = ["solid m"]
        for t in idx.tolist():
            lines += ["facet normal 0 0 0", "outer loop"] + [f"vertex {' '.join(map(repr, v[i].tolist()))}"
                                                             for i in t] + ["endloop", "endfacet"]
        lines += ["endsolid m"]
    else:  # legacy VTK polydata
        lines = ["# vtk DataFile Version 3.0", "m", "ASCII", "DATASET POLYDATA", f"POINTS {len(v)} double"]
        lines += [" ".join(map(repr, p)) for p in v.tolist()]
        lines += [f"POLYGONS {len(f)} {4 * len(f)}"] + ["3 " + " ".join(str(int(i)) for i in t) for t in f.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


@functools.lru_cache(maxsize=1)
def _seed_files() -> dict[str, bytes]:
    """A small valid sphere in each format, as bytes."""
    s = sphere_mesh(1)
    with tempfile.TemporaryDirectory() as tmp:
        return {fmt: _write(fmt, Path(tmp) / f"s.{fmt.split('-')[0]}", s.vertices, s.faces).read_bytes()
                for fmt in FORMATS}


@st.composite
def mutated_files(draw):
    """(format, bytes): a valid seed file damaged by a few flips, cuts, insertions and splices, or pure noise."""
    fmt = draw(st.sampled_from(FORMATS))
    if draw(st.integers(0, 4)) == 0:
        return fmt, draw(st.binary(max_size=1500))
    b = bytearray(_seed_files()[fmt])
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "delete", "splice", "number"]))
        i = draw(st.integers(0, len(b)))
        if op == "flip" and i < len(b):
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "cut":
            del b[i:]
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del b[i:i + draw(st.integers(1, 64))]
        elif op == "splice":
            other = _seed_files()[draw(st.sampled_from(FORMATS))]
            b = b[:i] + other[draw(st.integers(0, len(other))):]
        else:
            b[i:i] = draw(st.sampled_from([b"-1", b"99999999999", b"nan", b"1e309", b"0", b"4294967295"]))
    return fmt, bytes(b)


# --- read_mesh ------------------------------------------------------------------------------------


@settings(PROFILE)
@given(arrays=mesh_arrays(), fmt=st.sampled_from(FORMATS))
def test_read_mesh_on_written_arrays(arrays, fmt):
    v, f, _ = arrays
    with tempfile.TemporaryDirectory() as tmp:
        path = _write(fmt, Path(tmp) / f"m.{fmt.split('-')[0]}", v, f)
        got = ours_or_result(read_mesh, path)
    if isinstance(got, MumatchError):
        assert not (_is_valid_input(v, f) and fmt not in ("stl",) and np.abs(v).max() < 1e300), \
            f"a valid mesh was refused: {got}"
        return
    assert_valid_mesh(got)
    if fmt != "stl" and _is_valid_input(v, f):  # numbering-preserving formats give the arrays back
        assert got.n_vertices == len(v)
        np.testing.assert_array_equal(got.faces, np.asarray(f, dtype=np.int64))
        np.testing.assert_allclose(got.vertices, v, rtol=1e-12)


@settings(PROFILE)
@given(case=mutated_files())
def test_read_mesh_on_damaged_files(case):
    fmt, data = case
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"m.{fmt.split('-')[0]}"
        path.write_bytes(data)
        got = ours_or_result(read_mesh, path)
    if not isinstance(got, MumatchError):
        assert_valid_mesh(got)


# --- grooming -------------------------------------------------------------------------------------


def _check_groomed(objects, labels: np.ndarray, spacing, smooth: float):
    assert all(o.status in ("ok", "touches border", "empty", "too small", "failed") for o in objects)
    for o in objects:
        assert o.message.strip() or o.status == "ok"
        if o.mesh is None:
            continue
        assert_valid_mesh(o.mesh)
        # Known geometry: the surface lies within the label's bounding box grown by the crop's padding
        # (margin 2, or 3 sigma + 1 voxels of blur per axis).
        idx = np.argwhere(labels == o.label)
        sigma = smoothing_sigma(smooth, spacing) if smooth else np.zeros(3)
        grow = np.maximum(2, np.ceil(3 * sigma) + 1)
        lo, hi = (idx.min(0) - grow) * spacing, (idx.max(0) + grow) * spacing
        assert np.all(o.mesh.vertices >= lo - 1e-9) and np.all(o.mesh.vertices <= hi + 1e-9)
        assert o.volume >= 0 and o.area > 0


@settings(PROFILE)
@given(vol=label_volumes(), smooth=st.sampled_from([0.0, 1.0]), min_vertices=st.sampled_from([4, 100]))
def test_groom_labels_on_random_volumes(vol, smooth, min_vertices):
    labels, spacing = vol
    got = ours_or_result(groom_labels, labels, spacing=spacing, smooth=smooth, min_vertices=min_vertices)
    if isinstance(got, MumatchError):
        return
    lab = np.asarray(labels).astype(np.int64)
    assert [o.label for o in got] == sorted(set(np.unique(lab).tolist()) - {0})
    _check_groomed(got, lab, np.asarray(spacing, float), smooth)


@settings(PROFILE)
@given(vol=label_volumes(), resample=st.sampled_from([None, 100]))
def test_groom_to_folder_on_random_volumes(vol, resample):
    labels, spacing = vol
    cfg = Config().replace("groom", min_vertices=4, smooth=0.0)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "vol.npy"
        np.save(src, labels)
        out = Path(tmp) / "out"
        got = ours_or_result(groom_to_folder, src, out, cfg, spacing=spacing if len(spacing) == 3 else None,
                             resample_to=resample)
        left = sorted(p.name for p in out.rglob(".*")) if out.exists() else []
        assert not left, f"temporary files left behind: {left}"
        if isinstance(got, MumatchError):
            return
        table, written = got
        assert (out / "objects.csv").is_file()
        assert len((out / "objects.csv").read_text().splitlines()) == len(table) + 1
        for path in written:
            assert_valid_mesh(read_mesh(path))


# --- preparation ----------------------------------------------------------------------------------

PREP_CONFIG = Config().replace("resample", n_vertices=100).replace("spectral", n_eigen=10) \
    .replace("descriptors", n_eigen=10, n_hks=4, n_wks=4)


def _check_prepared(p, cfg):
    n = p.n_vertices
    assert n >= 3 and p.vertices.shape == (n, 3) and np.isfinite(p.vertices).all()
    assert p.faces.min() >= 0 and p.faces.max() < n
    assert p.mass.shape == (n,) and np.all(p.mass > 0)
    assert p.evecs.shape[0] == n and np.isfinite(p.evecs).all() and np.isfinite(p.evals).all()
    assert np.isfinite(p.mean_geodesic) and p.mean_geodesic > 0
    assert p.descriptors.shape[0] == n and np.isfinite(p.descriptors).all()
    prov = p.provenance
    assert prov.input_vertex.shape == (n,) and prov.resampled_vertex.shape == (p.n_input_vertices,)
    assert prov.resampled_vertex.min() >= 0 and prov.resampled_vertex.max() < n


@settings(PROFILE)
@given(arrays=mesh_arrays())
def test_prepare_on_random_meshes(arrays):
    v, f, clean = arrays
    with np.errstate(all="ignore"):
        mesh = Mesh(v, f, name="random")
    got = ours_or_result(prepare, mesh, PREP_CONFIG, cache=Cache(enabled=False))
    if isinstance(got, MumatchError):
        assert not clean, f"a clean sphere was refused: {got}"
        return
    _check_prepared(got, PREP_CONFIG)


def test_profiles_are_registered():
    assert settings.get_profile("ci").max_examples <= 50
    assert settings.get_profile("long").max_examples >= 500
    assert PROFILE.max_examples in (settings.get_profile("ci").max_examples,
                                    settings.get_profile("long").max_examples)


@pytest.mark.parametrize("fmt", FORMATS)
def test_seed_files_read_back(fmt, tmp_path):
    # The mutation seeds are valid: damaged versions start from a readable file.
    path = tmp_path / f"s.{fmt.split('-')[0]}"
    path.write_bytes(_seed_files()[fmt])
    m = read_mesh(path)
    assert m.n_faces == 80
