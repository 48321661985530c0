"""A scene source registered from outside the package runs the whole pipeline (docs/howto.md, "Bring
your own scenes"): here a folder of datasets someone already has, linked in by the source's data stage."""

from __future__ import annotations

import pytest

from tests.conftest import TINY
from trajhf_rl import stages
from trajhf_rl.pipeline import SCENE_SOURCES, SceneSourceSpec, register_scene_source, run_pipeline


@pytest.fixture()
def my_folder(tmp_path):
    """Datasets of another origin: a pretraining set, the style's scenes (with the normal counterfactual,
    for mining) and normal driving."""
    root = tmp_path / "my-scenes"
    stages.highway_dataset(root / "pretraining", "normal", 24, seed=1, progress=False)
    stages.highway_dataset(root / "styled", "aggressive", 40, seed=2, counterfactual="normal", progress=False)
    stages.highway_dataset(root / "normal", "normal", 16, seed=3, progress=False)
    return root


def test_a_registered_source_runs_the_pipeline(tmp_path, my_folder):
    seen = []

    def link_my_folder(cfg, data_dir):
        seen.append(cfg["source"])
        data_dir.mkdir(parents=True, exist_ok=True)
        for name, target in (("mixture", "pretraining"), (cfg["style"], "styled"), ("normal", "normal")):
            (data_dir / name).symlink_to(my_folder / target)

    register_scene_source("my-folder", SceneSourceSpec(link_my_folder, doc="datasets of mine"))
    try:
        out = tmp_path / "run"
        res = run_pipeline(["style=aggressive", f"out={out}", "source=my-folder", *TINY, "closed_loop.episodes=0"])
        assert seen == ["my-folder"] and (out / "data" / "done").is_file()
        assert res["mining"]["kept"] > 0 and set(res["splits"]) >= {"aggressive", "normal"}
        assert (out / "finetune" / "model" / "config.json").is_file()
        with pytest.raises(ValueError, match="registered already"):
            register_scene_source("my-folder", SceneSourceSpec(link_my_folder))
        with pytest.raises(ValueError, match="expected a SceneSourceSpec"):
            register_scene_source("other", link_my_folder)
    finally:
        SCENE_SOURCES.pop("my-folder", None)
