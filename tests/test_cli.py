import json
import subprocess
import sys

import pytest

from trajhf_rl import cli
from trajhf_rl.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "trajhf_rl.cli", *args], capture_output=True, text=True, timeout=300)


def test_highway_then_info(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["data", "highway", "--style", "defensive", "--scenes", "8", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["data", "info", str(out), "--json"]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card["num_scenes"] == 8 and card["source"] == "highway" and card["style"] == "defensive"
    assert set(card["splits"]) == {"train", "val", "test"}
    # a second write into the same folder is refused in one line, non-zero
    r = run("data", "highway", "--style", "normal", "--scenes", "4", "--out", str(out))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "already holds a dataset" in r.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["data", "highway", "--style", "sporty", "--scenes", "4", "--out", "{tmp}/a"], "unknown style 'sporty'"),
        (
            ["data", "highway", "--style", "normal", "--scenes", "4", "--suite", "moon", "--out", "{tmp}/a"],
            "unknown suite",
        ),
        (["data", "commonroad", "{tmp}/empty", "--out", "{tmp}/b"], "holds no .xml files"),
        (["data", "info", "{tmp}/empty"], "not a dataset"),
    ],
)
def test_bad_arguments_one_line(tmp_path, args, message):
    (tmp_path / "empty").mkdir()
    r = run(*[a.format(tmp=tmp_path) for a in args])
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and r.stderr.strip().count("\n") == 0
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_commonroad_cli(tmp_path, ngsim_dir, capsys):
    out = tmp_path / "ng"
    files = [str(ngsim_dir / "USA_US101-4_1_T-1.xml"), str(ngsim_dir / "USA_US101-3_1_T-1.xml")]
    assert main(["data", "commonroad", *files, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    main(["data", "info", str(out), "--json"])
    card = json.loads(capsys.readouterr().out)
    assert card["source"] == "commonroad" and card["num_scenes"] > 100
    assert [f["version"] for f in card["files"]] == ["2018b", "2020a"]
    # normal driving of the recording: the scenes no style's rules select, with the counts in the card
    assert main(["prefs", "normal", "--data", str(out), "--out", str(tmp_path / "normal")]) == 0
    capsys.readouterr()
    main(["data", "info", str(tmp_path / "normal"), "--json"])
    normal = json.loads(capsys.readouterr().out)
    c = normal["counts"]
    assert normal["kind"] == "normal_driving" and c["input"] == card["num_scenes"]
    assert (
        normal["num_scenes"]
        == c["kept"]
        == c["input"] - c["dropped_aggressive_scenarios"] - c["dropped_defensive_scenarios"]
    )
    assert 0 < c["kept"] < c["input"]


def test_prefs_normal_refuses_generated_data(tmp_path):
    out = tmp_path / "hw"
    assert main(["data", "highway", "--style", "normal", "--scenes", "4", "--out", str(out), "--quiet"]) == 0
    r = run("prefs", "normal", "--data", str(out), "--out", str(tmp_path / "n"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "card source 'commonroad'" in r.stderr and "got source 'highway'" in r.stderr
    assert not (tmp_path / "n").exists()


def test_overrides_on_both_sides_of_an_option_and_their_sources(capsys):
    """``key=value`` overrides may stand before, between and after options; --print-config says where
    each value came from (default, preset, style file, caller); a stray argument is still an error."""
    argv = ["pipeline", "--style", "aggressive", "source=commonroad", "--out", "x", "preset=fast"]
    assert cli.main([*argv, "safety_rounds.rounds=0", "--print-config"]) == 0
    out = capsys.readouterr().out
    assert "source: commonroad  # caller" in out and "  rounds: 0  # caller" in out
    assert "  steps: 1000  # preset fast" in out  # pretrain.steps
    assert "  alpha: 0.4  # style file aggressive" in out  # the style file's measured setting
    assert "seed: 0  # default (pipeline.yaml)" in out
    with pytest.raises(SystemExit):
        cli.main([*argv, "--bogus"])
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
    assert cli.main(["pipeline", "--style", "aggressive", "preset=nope", "--print-config"]) == 2
    assert "no such preset (presets: fast, full)" in capsys.readouterr().err
