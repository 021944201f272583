import pytest
import yaml

from napari_mumatch.engine.config import Config, config_from_dict, dump_config, load_config
from napari_mumatch.engine.errors import ConfigError


def test_defaults_follow_the_paper():
    c = Config()
    assert c.resample.n_vertices == 2000
    assert c.spectral.n_eigen == 100
    assert c.descriptors.n_hks + c.descriptors.n_wks == 100


def test_dump_round_trips_and_documents_every_key():
    text = dump_config()
    assert config_from_dict(yaml.safe_load(text)) == Config()
    data = yaml.safe_load(text)
    n_keys = sum(len(v) for v in data.values())
    # every key is preceded by a comment line
    assert text.count("\n  # ") == n_keys


def test_load_partial_file(tmp_path):
    p = tmp_path / "c.yml"
    p.write_text("resample:\n  n_vertices: 500\n")
    c = load_config(p)
    assert c.resample.n_vertices == 500 and c.spectral.n_eigen == 100


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("resample:\n  n_vertice: 5\n", "did you mean 'n_vertices'"),
        ("resampling:\n  n_vertices: 5\n", "unknown configuration key 'resampling'"),
        ("resample:\n  n_vertices: many\n", "expected an integer"),
        ("resample:\n  n_vertices: 5\n", "out of range"),
        ("geodesics:\n  method: fast\n", "not one of heat, exact"),
        ("cache:\n  enabled: 3\n", "expected true or false"),
        ("resample: [1, 2]\n", "must be a mapping"),
        ("resample:\n  n_vertices: [1, 2\n", "not valid YAML"),
    ],
)
def test_bad_config_files_give_one_line_errors(tmp_path, text, fragment):
    p = tmp_path / "c.yml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    msg = str(info.value)
    assert fragment in msg and "\n" not in msg and str(p) in msg


def test_yaml_is_loaded_safely(tmp_path):
    p = tmp_path / "c.yml"
    p.write_text("resample: !!python/object/apply:os.system ['echo pwned']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p)


def test_docs_configuration_page_is_current():
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "configuration.md").read_text()
    assert dump_config() in page, "regenerate docs/configuration.md from `mumatch config --dump`"
