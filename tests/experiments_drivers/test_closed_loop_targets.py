"""recipes/experiments/closed_loop_targets.py: the closed-loop targets read back from the experiment's JSON."""

from __future__ import annotations

import json

import pytest

from . import load_driver


def _summary(pdms: float, coll: float, off: float) -> dict:
    return {"pdms": pdms, "collision_rate": coll, "offroad_rate": off}


def _result() -> dict:
    """Two seeds of one aggressive row that meets every target, one seed of a row that collides."""
    planners = {
        "w/o FT": {"summary": _summary(0.95, 0.0, 0.0)},
        "good seed0": {"summary": _summary(0.97, 0.0, 0.0)},
        "good seed1": {"summary": _summary(0.99, 0.02, 0.0)},
        "bad seed0": {"summary": _summary(0.90, 0.10, 0.0)},
    }
    oracle = {
        "good seed0": {"delta_speed": 1.2, "delta_headway": -0.4},
        "good seed1": {"delta_speed": 1.4, "delta_headway": -0.6},
        "bad seed0": {"delta_speed": 2.0, "delta_headway": -0.1},
    }
    groups = {"good": ["good seed0", "good seed1"], "bad": ["bad seed0"]}
    return {"planners": planners, "style": {"oracle": oracle}, "groups": groups, "episodes": 50, "duration_s": 20.0}


def test_targets_table_means_over_seeds_and_thresholds():
    mod = load_driver("closed_loop_targets")

    def ci95(vals):
        v = [x for x in vals if x is not None]
        if not v:
            return float("nan"), float("nan")
        if len(v) == 1:
            return float(v[0]), float("nan")
        m = sum(v) / len(v)
        return m, 0.5

    lines = mod.targets_table(_result(), "aggressive", ci95)
    good = next(line for line in lines if line.startswith("| good "))
    bad = next(line for line in lines if line.startswith("| bad "))
    # the good row: speed mean 1.3 (>= 1.0), headway -0.5 (<= -0.3), collisions 0.01, PDMS 0.98
    assert "1.300 ± 0.500 met" in good and "-0.500 ± 0.500 met" in good and "0.980 ± 0.500 met" in good
    assert good.rstrip().endswith("| yes |")
    # the bad row: one seed (no interval); headway -0.1 misses, 10 % collisions miss, PDMS 0.90 misses
    assert "-0.100 not met" in bad and "0.100 not met" in bad and "0.900 not met" in bad
    assert "2.000 met" in bad and bad.rstrip().endswith("| no |")


def test_targets_unknown_style_and_missing_oracle(tmp_path):
    mod = load_driver("closed_loop_targets")

    def ci95(vals):
        return float(vals[0]) if vals[0] is not None else float("nan"), float("nan")

    with pytest.raises(SystemExit, match="no closed-loop targets for style 'sporty'"):
        mod.targets_table(_result(), "sporty", ci95)
    res = _result()
    del res["style"]["oracle"]["bad seed0"]
    bad = next(line for line in mod.targets_table(res, "aggressive", ci95) if line.startswith("| bad "))
    assert "- not measured" in bad and bad.rstrip().endswith("| no |")


def test_main_reads_the_experiment_folder(tmp_path, capsys):
    mod = load_driver("closed_loop_targets")
    f = tmp_path / "closed_loop" / "aggressive" / "highway.json"
    f.parent.mkdir(parents=True)
    f.write_text(json.dumps({**_result(), "record": {"code": "abc1234"}}))
    md = tmp_path / "targets.md"
    text = mod.main(
        ["--out-dir", str(tmp_path), "--styles", "aggressive", "--suites", "highway", "merge", "--markdown", str(md)]
    )
    assert "### aggressive, highway (50 episodes of 20 s per planner, code `abc1234`)" in text
    assert md.read_text().strip() == text.strip()
    assert "merge.json: not run" in capsys.readouterr().err


def test_check_targets_thresholds_missing_and_nan():
    """The shared check: each side of a threshold, a NaN figure and an absent one are not met."""
    from trajhf_rl.experiments.targets import check_targets

    figs = {
        "delta_speed": {"mean": 1.0, "ci95": 0.2},  # exactly at the >= 1.0 threshold: met
        "delta_headway": {"mean": -0.29, "ci95": 0.1},  # 0.29 s shorter: not the 0.3 s asked
        "collision_rate": {"mean": float("nan"), "ci95": float("nan")},
        "pdms": {"mean": 0.96, "ci95": float("nan")},
    }  # offroad_rate absent
    got = {c["figure"]: c for c in check_targets(figs, "aggressive")}
    assert [got[k]["met"] for k in ("delta_speed", "delta_headway", "collision_rate", "offroad_rate", "pdms")] == [
        True,
        False,
        False,
        False,
        True,
    ]
    assert not got["collision_rate"]["measured"] and not got["offroad_rate"]["measured"]
    assert got["delta_headway"]["measured"] and got["delta_headway"]["ci95"] == 0.1
    slower = check_targets({"delta_speed": {"mean": -0.5, "ci95": 0.1}}, "defensive")[0]
    faster = check_targets({"delta_speed": {"mean": 0.5, "ci95": 0.1}}, "defensive")[0]
    assert slower["met"] and not faster["met"]
    assert check_targets(figs, "user-style") == []
