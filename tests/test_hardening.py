"""Careless and hostile input to the CLI, configs, datasets and studies: every case ends in a clear
one-line error naming what was wrong and a non-zero exit, with nothing written or changed."""

import json
import os
import subprocess
import sys

import pytest

from trajhf_rl import cli
from trajhf_rl.data.dataset import SceneDataset, check_output_dir, stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.training.config import ConfigError, apply_overrides


def run_cli(args, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(args)
    return e.value.code, capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["data", "highway", "--style", "normal", "--scenes", "4", "--out", "X", "--workers", "0"],
            "--workers: must be >= 1",
        ),
        (["data", "highway", "--style", "normal", "--scenes", "0", "--out", "X"], "--scenes: must be >= 1"),
        (
            ["data", "highway", "--style", "normal", "--scenes", "4", "--out", "X", "--raster-rows", "0"],
            "--raster-rows",
        ),
        (
            ["data", "highway", "--style", "normal", "--scenes", "4", "--out", "X", "--raster-resolution", "-1"],
            "must be > 0.0",
        ),
        (
            ["data", "highway", "--style", "normal", "--scenes", "4", "--out", "X", "--raster-resolution", "0"],
            "must be > 0.0",
        ),
        (["data", "highway", "--style", "normal", "--scenes", "4", "--out", "X", "--max-agents", "0"], "--max-agents"),
        (["data", "commonroad", "a.xml", "--out", "X", "--stride", "0"], "--stride: must be >= 0.05"),
        (["label", "serve", "--study", "S", "--port", "70000"], "--port: must be <= 65535"),
        (
            [
                "label",
                "create",
                "--study",
                "S",
                "--data",
                "D",
                "--scenes",
                "0",
                "--model-1",
                "a=b",
                "--model-2",
                "c=d",
                "--style",
                "aggressive",
                "--annotators",
                "x",
            ],
            "--scenes: must be >= 1",
        ),
    ],
)
def test_bad_arguments_are_refused_before_any_work(args, message, capsys, tmp_path):
    os.chdir(tmp_path)
    code, err = run_cli(args, capsys)
    assert code == 2 and message in err and "Traceback" not in err
    assert not (tmp_path / "X").exists()


def test_out_that_is_a_file_and_stale_tmp_siblings(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(Exception, match="is a file, not a folder"):
        check_output_dir(f)
    stale = tmp_path / ".ds.tmp-999999999"  # a pid that no process has
    stale.mkdir()
    check_output_dir(tmp_path / "ds")
    assert not stale.exists()


@pytest.mark.parametrize("card", ["[]", '{"schema_version": 1, "schema": {}}', "{"])
def test_data_info_on_a_bad_card(tmp_path, capsys, card):
    (tmp_path / "card.json").write_text(card)
    assert cli.main(["data", "info", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "card.json" in err and "Traceback" not in err


def test_data_info_json_into_a_closed_pipe(tmp_path, highway_scenes):
    td = stack_scenes(highway_scenes[0], SceneSchema())[:8]
    write_dataset(tmp_path / "ds", td, schema=SceneSchema(), meta={})
    code = (
        f"{sys.executable} -m trajhf_rl.cli data info --json {tmp_path / 'ds'} | head -c 10 >/dev/null; "
        "exit ${PIPESTATUS[0]}"
    )
    r = subprocess.run(["bash", "-c", code], capture_output=True, text=True)
    assert "BrokenPipe" not in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.steps=abc", "train.steps='abc': expected an integer"),
        ("train.lr=fast", "train.lr='fast': expected a number"),
        ("train.amp=3", "train.amp=3: expected true or false"),
        ("train=5", "'train' is a section"),
    ],
)
def test_overrides_with_a_wrong_type_name_the_key(override, message):
    cfg = {"train": {"steps": 10, "lr": 1e-3, "amp": False}}
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        apply_overrides(cfg, [override], strict=True)
    assert apply_overrides(cfg, ["train.lr=1", "train.steps=20.0"], strict=True)["train"] == {
        "steps": 20,
        "lr": 1.0,
        "amp": False,
    }


def test_recipe_errors_are_one_line_without_traceback(tmp_path):
    r = subprocess.run(
        [sys.executable, "recipes/pretrain/pretrain.py", f"data={tmp_path / 'none'}", "train.steps=abc"],
        capture_output=True,
        text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert r.returncode == 2 and "expected an integer" in r.stderr and "Traceback" not in r.stderr


def test_pretraining_refuses_an_empty_val_split(tmp_path, highway_scenes):
    from trajhf_rl.training.pretrain import pretrain

    td = stack_scenes(highway_scenes[0], SceneSchema())[:4]  # one recording: val and test stay empty
    td["recording_id"][:] = 0
    write_dataset(tmp_path / "ds", td, schema=SceneSchema(), meta={})
    assert SceneDataset(tmp_path / "ds").card["splits"]["val"] == 0
    with pytest.raises(Exception, match="split 'val' is empty"):
        pretrain([f"data={tmp_path / 'ds'}", f"out={tmp_path / 'run'}"])


def test_pipeline_refuses_an_unknown_style_before_any_stage(tmp_path):
    from trajhf_rl.data.profiles import ProfileError
    from trajhf_rl.pipeline import run_pipeline

    with pytest.raises(ProfileError, match="unknown style 'bogus'"):
        run_pipeline(["style=bogus", f"out={tmp_path / 'p'}"])
    assert not (tmp_path / "p" / "data").exists()


def test_label_commands_on_careless_folders(tmp_path, highway_scenes, capsys):
    from tests.labeling.helpers import make_study
    from trajhf_rl.labeling.study import StudyError

    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    with pytest.raises(StudyError, match="not an empty folder"):
        make_study(busy, highway_scenes, n=2, annotators=["a"])
    study = tmp_path / "s"
    make_study(study, highway_scenes, n=2, annotators=["a"])
    assert cli.main(["label", "export", "--study", str(study), "--out", str(busy)]) == 2
    assert "not an empty folder" in capsys.readouterr().err and sorted(os.listdir(busy)) == ["keep.txt"]
    os.remove(study / "study.sqlite")
    for cmd in (
        ["label", "boe", "--study", str(study)],
        ["label", "export", "--study", str(study), "--out", str(tmp_path / "e")],
    ):
        assert cli.main(cmd) == 2
        assert "study.sqlite is missing" in capsys.readouterr().err
    assert not (study / "study.sqlite").exists()


def test_resume_with_another_config_is_refused_unless_forced(tmp_path, highway_scenes):
    from trajhf_rl.training import pretrain as pre
    from trajhf_rl.training.state import ResumeError

    td = stack_scenes(highway_scenes[0], SceneSchema())
    write_dataset(tmp_path / "ds", td, schema=SceneSchema(), meta={})
    base = [
        f"data={tmp_path / 'ds'}",
        f"out={tmp_path / 'run'}",
        "train.steps=4",
        "train.batch_size=4",
        "checkpoint.every=2",
        "eval.every=100",
        "progress=false",
    ]
    pre.pretrain(base)
    with pytest.raises(ResumeError, match=r"train.lr: 0.001 -> 0.003"):
        pre.pretrain([*base, "train.lr=3e-3"])
    pre.pretrain([*base, "train.lr=3e-3", "force_resume=true"])
    rec = json.loads((tmp_path / "run" / "config.resolved.json").read_text())
    assert rec["train"]["lr"] == 3e-3 and rec["resumed_from"][0]["train"]["lr"] == 1e-3
    pre.pretrain([*base, "train.lr=3e-3", "train.num_threads=1"])  # threads cannot change the result: no refusal
