"""Typed configs: YAML + presets + dotted overrides, and errors that say how to fix them."""

from __future__ import annotations

import pytest
import yaml

from conla.config import ConfigError, flatten, load_config, parse_overrides, save_config
from conla.data.config import PrepareConfig
from conla.pipeline import PipelineConfig


def write(tmp_path, data) -> str:
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


SSV2 = {"dataset": {"format": "ssv2", "root": "v", "labels": "l.json", "annotations": "a.json"}}


def test_precedence_defaults_preset_file_overrides(tmp_path):
    path = write(tmp_path, {**SSV2, "preset": "debug", "pairs": {"per_clip": 3}})
    cfg = load_config(PrepareConfig, path, ["pairs.per_clip=5", "decode.workers=3"])
    assert cfg.pairs.size == 64  # from the preset
    assert cfg.pairs.per_clip == 5  # the override beats the file, which beat the preset
    assert cfg.decode.workers == 3
    assert cfg.pairs.interval_for("ssv2") == 30 and cfg.pairs.interval_for("bridge") == 5


def test_overrides_parse_yaml_values():
    assert parse_overrides(["a.b=3", "c=[1, 2]", "d=true", "e=null", "f=text"]) == {
        "a": {"b": 3},
        "c": [1, 2],
        "d": True,
        "e": None,
        "f": "text",
    }


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["pairs.sise=3"], "unknown key 'pairs.sise': did you mean 'pairs.size'?"),
        (["datset.root=x"], "unknown key 'datset': did you mean 'dataset'?"),
        (["pairs.size=big"], "pairs.size: expected an integer, got 'big'"),
        (["pairs.size=4"], "pairs.size: must be between 8 and 2048"),
        (["pairs.interval=0"], "pairs.interval: must be >= 1"),
        (["dataset.fraction=0"], "dataset.fraction: must be in (0, 1]"),
        (["dataset.format=webm"], "dataset.format: must be one of 'ssv2', 'bridge', 'manifest'"),
        (["decode.backend=decrd"], "did you mean 'decord'?"),
        (["decode.fallback=maybe"], "decode.fallback: expected true or false"),
        (["dataset.labels=null"], "dataset.labels: required for format 'ssv2'"),
        (["preset=huge"], "unknown preset 'huge' for PrepareConfig; known presets: debug, paper"),
        (["pairs.size"], "is not key=value"),
        (["pairs.per_clip=al"], "pairs.per_clip: expected int | 'all', got 'al' (did you mean 'all'?)"),
        (["pairs.per_clip=0"], "pairs.per_clip: must be a number >= 1 or 'all' (every valid start), got 0"),
        (["pairs.per_clip=-3"], "pairs.per_clip: must be a number >= 1 or 'all'"),
        (["pairs.per_clip=true"], "pairs.per_clip: expected int | 'all', got True"),
    ],
)
def test_bad_values_name_the_key_and_the_fix(tmp_path, overrides, message):
    with pytest.raises(ConfigError) as err:
        load_config(PrepareConfig, write(tmp_path, SSV2), overrides)
    assert message in str(err.value)


def test_per_clip_all_loads_and_round_trips(tmp_path):
    cfg = load_config(PrepareConfig, write(tmp_path, {**SSV2, "pairs": {"per_clip": "all"}}))
    assert cfg.pairs.per_clip == "all"
    assert load_config(PrepareConfig, write(tmp_path, SSV2), ["pairs.per_clip=all"]).pairs.per_clip == "all"
    assert load_config(PrepareConfig, write(tmp_path, SSV2), ["preset=paper"]).pairs.per_clip == "all"
    assert load_config(PrepareConfig, save_config(cfg, tmp_path / "saved.yaml")) == cfg
    with pytest.raises(ConfigError, match="per_clip: must be a number >= 1 or 'all'"):
        load_config(PrepareConfig, write(tmp_path, {**SSV2, "pairs": {"per_clip": 0}}))


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(PrepareConfig, tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("dataset: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(PrepareConfig, bad)
    bad.write_text("- a list\n")
    with pytest.raises(ConfigError, match="must hold a mapping"):
        load_config(PrepareConfig, bad)


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config(PrepareConfig, write(tmp_path, SSV2), ["pairs.size=128"])
    saved = save_config(cfg, tmp_path / "out" / "config.yaml")
    again = load_config(PrepareConfig, saved)
    assert again == cfg
    flat = flatten(cfg.to_dict())
    assert flat["pairs.size"] == 128 and flat["dataset.format"] == "ssv2"


def test_pipeline_defaults_need_no_file():
    cfg = load_config(PipelineConfig, None, ["sample.clips=4"])
    assert cfg.sample.clips == 4 and cfg.datasets == ["ssv2", "bridge"]
    with pytest.raises(ConfigError, match="datasets"):
        load_config(PipelineConfig, None, ["datasets=[ssv2, kinetics]"])


def test_shipped_configs_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    load_config(PrepareConfig, root / "local" / "prepare.yaml")
    load_config(PipelineConfig, root / "local" / "pipeline.yaml")
    ssv2 = load_config(PrepareConfig, root / "prepare_ssv2.yaml")
    bridge = load_config(PrepareConfig, root / "prepare_bridge.yaml")
    assert ssv2.pairs.size == 256 and bridge.pairs.interval_for("bridge") == 5
    assert ssv2.pairs.per_clip == bridge.pairs.per_clip == "all"  # every valid start, as the headers say


def test_cluster_runtime_env_parses():
    from pathlib import Path

    env = yaml.safe_load((Path(__file__).resolve().parents[1] / "cluster" / "runtime_env.yaml").read_text())
    assert set(env) <= {"env_vars", "excludes"} and all(isinstance(v, str) for v in env["env_vars"].values())


def test_numbers_in_exponent_notation_are_numbers(tmp_path):
    """PyYAML reads 1e-4 (no dot) as a string; a learning rate written that way must still load."""
    from conla.train.config import Stage1Config

    config = tmp_path / "stage1.yaml"
    config.write_text("optim:\n  lr: 3e-4\n")
    cfg = load_config(Stage1Config, config, ["loss.temperature=7e-2"])
    assert cfg.optim.lr == 3e-4 and cfg.loss.temperature == 0.07
    with pytest.raises(ConfigError, match="optim.lr: expected a number, got 'fast'"):
        load_config(Stage1Config, None, ["optim.lr=fast"])
