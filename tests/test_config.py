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


def test_load_recipe_names_the_missing_file():
    from trajhf_rl.training.recipes import load_recipe

    assert hasattr(load_recipe("pretrain/pretrain"), "main")
    with pytest.raises(FileNotFoundError, match="no such recipe"):
        load_recipe("nope/nope")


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
