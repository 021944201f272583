"""`mumatch batch` options: --dfm, --pairs, --dashboard (on a shared 2-worker LocalCluster)."""

from __future__ import annotations

import re

import pytest

pytest.importorskip("distributed")
torch = pytest.importorskip("torch")

from napari_mumatch.cli import main  # noqa: E402
from napari_mumatch.engine import batch, cluster  # noqa: E402
from napari_mumatch.engine.config import DFMConfig, load_config  # noqa: E402
from napari_mumatch.engine.dfm import DFMModel, descriptor_settings, save_model  # noqa: E402

from .test_batch import make_folder  # noqa: E402


@pytest.fixture(scope="module")
def client():
    c = cluster.make_client(2)
    yield c
    cluster.close_client(c)


def run_cli(*args) -> int:
    return main(["batch", *map(str, args)])


def test_dfm_results_equal_mumatch_match(tmp_path, client):
    folder, cfg_file = make_folder(tmp_path, names="ab")
    cfg = load_config(cfg_file).replace("cache", folder=str(tmp_path / "cache"))  # shared by the runs below
    d_in = cfg.descriptors.n_hks + cfg.descriptors.n_wks
    model = save_model(tmp_path / "model.pt", DFMModel.new(d_in, DFMConfig(seed=4), descriptor_settings(cfg)))
    out = tmp_path / "out"
    assert run_cli(folder, "-o", out, "--all-pairs", "--dfm", model, "--config", cfg_file,
                   "--cache-dir", cfg.cache.folder, "--scheduler", client.scheduler.address, "-q") == 0
    manifest = batch.read_manifest(out)
    assert manifest["dfm_model"]["sha256"] == batch.file_sha256(model)
    cli_csv = tmp_path / "match.csv"
    assert main(["match", str(folder / "a.ply"), str(folder / "b.ply"), "-o", str(cli_csv), "--dfm", str(model),
                 "--config", str(cfg_file), "--cache-dir", str(tmp_path / "cli-cache"), "-q"]) == 0
    assert (out / "pairs" / "a__b.csv").read_bytes() == cli_csv.read_bytes()
    # another model is another result: the pair is recomputed, not taken as done
    other = save_model(tmp_path / "other.pt", DFMModel.new(d_in, DFMConfig(seed=5), descriptor_settings(cfg)))
    assert batch.run_batch(folder, out, ("all", None), cfg, client=client, model=other).done == 1
    # a model trained with other descriptors fails every pair with the model's one-line message
    wrong = save_model(tmp_path / "wrong.pt", DFMModel.new(d_in, DFMConfig(), {**descriptor_settings(cfg), "n_hks": 3}))
    res = batch.run_batch(folder, tmp_path / "wrong", ("all", None), cfg, client=client, model=wrong)
    entry = res.manifest["pairs"]["a__b"]
    assert res.failed == 1 and "descriptors.n_hks" in entry["message"] and "\n" not in entry["message"]


def test_pairs_csv(tmp_path, client, capsys):
    folder, cfg_file = make_folder(tmp_path)
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("source,target\nc,a\nb,c\nc,a\n")
    out = tmp_path / "out"
    assert run_cli(folder, "-o", out, "--pairs", pairs, "--config", cfg_file,
                   "--scheduler", client.scheduler.address, "-q") == 0
    manifest = batch.read_manifest(out)
    assert list(manifest["pairs"]) == ["c__a", "b__c"] and manifest["pairs_mode"] == ["csv", str(pairs)]
    assert sorted(p.name for p in (out / "pairs").iterdir()) == ["b__c.csv", "b__c.npz", "c__a.csv", "c__a.npz"]
    capsys.readouterr()
    for text, needle in (("source,target\nc,a\na,zz\n", "line 3: 'zz' is not a mesh of the folder"),
                         ("source,target\nb,b\n", "line 2: source and target are both 'b'"),
                         ("from,to\na,b\n", "needs a header with columns source,target")):
        pairs.write_text(text)
        assert run_cli(folder, "-o", tmp_path / "bad", "--pairs", pairs, "--workers", "1") == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"mumatch: error: {pairs}: ") and needle in err
        assert not (tmp_path / "bad").exists()  # refused before anything was written


def test_dashboard_address(tmp_path, client, capsys):
    folder, cfg_file = make_folder(tmp_path, names="ab")
    assert run_cli(folder, "-o", tmp_path / "out", "--reference", "a", "--dashboard", "--config", cfg_file,
                   "--scheduler", client.scheduler.address) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("dask dashboard: "))
    port = client.scheduler_info()["services"]["dashboard"]
    assert re.fullmatch(rf"dask dashboard: http://[\w.\-]+:{port}/status", line)
    note = cluster.dashboard_address(client)  # this process's own cluster: says when bokeh is missing
    try:
        import bokeh  # noqa: F401
        assert note == client.dashboard_link
    except ImportError:
        assert note.startswith(client.dashboard_link) and "bokeh" in note
