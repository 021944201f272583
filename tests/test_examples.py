"""The examples gallery (examples/*.py) runs and gets its known answers."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("mirror", [False, True])
def test_match_two_shapes(mirror):
    err, reflected, corr = load("match_two_shapes").run(vertices=600, mirror=mirror)
    assert reflected == mirror
    assert err < 0.06, err  # mean geodesic error / sqrt(area) against the constructed truth


def test_limb_bud_statistics():
    result, groups, anova, (length, signed), expected, radius = load("limb_bud_statistics").run(
        vertices=600, permutations=99)
    assert sorted(groups) == list("AAAABBBB") and not result.failures
    assert anova["p_value"] < 0.1  # the planted bump separates the groups
    peak = length.argmax()
    assert signed[peak] > 0  # group B bulges outwards at the peak
    assert np.linalg.norm(result.reference.vertices[peak] - expected) < 2 * radius


def test_batch_from_python(tmp_path):
    first, again, results, events = load("batch_from_python").run(tmp_path, meshes=4, vertices=300)
    assert (first.done, first.failed) == (3, 0) and (again.done, again.skipped) == (0, 3)
    assert sorted(results) == ["egg0__egg1", "egg0__egg2", "egg0__egg3"]
    assert [k for k, _ in events].count("done") == 3


def test_collection_consistency():
    module = load("collection_consistency")
    result, before, after = module.run(vertices=400)
    assert result.replaced == [module.WRONG]
    assert before[module.WRONG] > 0.3 and after[module.WRONG] < 0.06  # back to the others' precision
    assert max(e for pair, e in after.items() if pair != module.WRONG) < 0.08


@pytest.mark.parametrize("name", sorted(p.stem for p in EXAMPLES.glob("*.py")))
def test_every_example_has_a_title_and_a_main(name):
    module = load(name)
    lines = module.__doc__.strip().splitlines()
    assert lines[0] and set(lines[1]) == {"="} and callable(module.main)
