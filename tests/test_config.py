import pytest

from trajhf_rl.training.config import ConfigError, apply_overrides, load_config


def test_overrides_parse_types():
    cfg = apply_overrides({"a": {"b": 1}}, ["a.b=2", "lr=5e-4", "name=run1", "flag=true", "none=null", "l=[1, 2]"])
    assert cfg == {"a": {"b": 2}, "lr": 5e-4, "name": "run1", "flag": True, "none": None, "l": [1, 2]}


def test_strict_overrides_name_the_key(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("train:\n  lr: 1.0e-3\n")
    assert load_config(p, ["train.lr=1e-2"])["train"]["lr"] == 1e-2
    with pytest.raises(ConfigError, match="unknown key 'train.lrr'"):
        load_config(p, ["train.lrr=1"])
    with pytest.raises(ConfigError, match="not of the form key=value"):
        load_config(p, ["train.lr"])
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_entry_points_name_a_missing_config_and_an_unknown_entry():
    from trajhf_rl.training.entrypoints import config_path, entry_module

    assert callable(entry_module("pretrain").pretrain)
    with pytest.raises(FileNotFoundError, match="no such config"):
        config_path("nope")
    with pytest.raises(ValueError, match="entry point must be one of pretrain, finetune, reward-model"):
        entry_module("nope")


def test_settings_mapping_is_checked_like_overrides(tmp_path):
    from trajhf_rl.training.config import ConfigError, resolve_config

    p = tmp_path / "c.yaml"
    p.write_text("seed: 0\ntrain:\n  lr: 0.001\n  steps: 10\n  tags: [a]\n")
    cfg = resolve_config(p, {"train": {"steps": 20}, "seed": 3, "train.tags": ["b", "c"]})
    assert cfg == {"seed": 3, "train": {"lr": 0.001, "steps": 20, "tags": ["b", "c"]}}
    assert resolve_config(p, ["train.steps=5"])["train"]["steps"] == 5
    assert resolve_config(p) == resolve_config(p, {})
    with pytest.raises(ConfigError, match="unknown key 'train.lrr'"):
        resolve_config(p, {"train.lrr": 1})
    with pytest.raises(ConfigError, match="expected an integer"):
        resolve_config(p, {"train": {"steps": "many"}})
    with pytest.raises(ConfigError, match="expected a list of key=value overrides or a mapping"):
        resolve_config(p, "train.steps=5")


def test_open_sections_take_new_keys_but_check_known_ones(tmp_path):
    from trajhf_rl.training.config import ConfigError, load_config

    f = tmp_path / "c.yaml"
    f.write_text("a: 1\nstage:\n  steps: 10\n")
    cfg = load_config(f, ["stage.lr=0.5", "stage.model.dim=8"], open_sections=("stage",))
    assert cfg["stage"] == {"steps": 10, "lr": 0.5, "model": {"dim": 8}}
    with pytest.raises(ConfigError, match="expected an integer"):
        load_config(f, ["stage.steps=abc"], open_sections=("stage",))  # a known key keeps its type
    with pytest.raises(ConfigError, match="unknown key 'b'"):
        load_config(f, ["b=1"], open_sections=("stage",))  # outside the open sections: strict
