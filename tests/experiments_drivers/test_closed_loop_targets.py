"""recipes/experiments/closed_loop_targets.py: the closed-loop targets read back from the experiment's JSON."""

from __future__ import annotations

import json

import pytest

from . import load_driver


def _summary(pdms: float, collisions: int, off: int, episodes: int = 200) -> dict:
    return {
        "pdms": pdms,
        "episodes": episodes,
        "collisions": collisions,
        "collision_rate": collisions / episodes,
        "offroads": off,
        "offroad_rate": off / episodes,
    }


def _oracle(dv: float, dh: float, lc: float = 0.6) -> dict:
    return {
        "delta_speed": dv,
        "delta_headway": dh,
        "baseline": "w/o FT + safety selection",
        "lane_changes": lc,
        "baseline_lane_changes": 0.4,
        "style_lane_changes": 0.9,
    }


def _result() -> dict:
    """Two seeds of one aggressive row that meets every target, one seed of a row that collides."""
    planners = {
        "w/o FT + safety selection": {"summary": _summary(0.975, 0, 0)},
        "good seed0": {"summary": _summary(0.97, 1, 0)},
        "good seed1": {"summary": _summary(0.99, 1, 0)},
        "bad seed0": {"summary": _summary(0.90, 20, 0)},
    }
    oracle = {
        "good seed0": _oracle(2.2, -0.6),
        "good seed1": _oracle(2.6, -0.8),
        "bad seed0": _oracle(2.5, -0.1, lc=0.3),
    }
    groups = {"good": ["good seed0", "good seed1"], "bad": ["bad seed0"], "wo_ft+select": ["w/o FT + safety selection"]}
    return {"planners": planners, "style": {"oracle": oracle}, "groups": groups, "episodes": 200, "duration_s": 20.0}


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
    # the good row: speed +2.4 (every seed >= 2.0, interval > 0), headway -0.7, 2 collisions in 400 episodes
    # (0.5 %, Wilson upper 1.8 %, 0.5 points over the baseline's 0), PDMS 0.98 against 0.975, lane changes
    # 0.6 against the baseline's 0.4 toward the profile's 0.9
    assert "2.400 ± 0.500 met" in good and "-0.700 ± 0.500 met" in good and "| 0.005 met |" in good
    assert good.rstrip().endswith("| yes |"), good
    # the bad row: one seed (no interval, so the every-seed target is not met), 20 collisions in 200 (10 %),
    # PDMS 0.075 under the baseline's, lane changes away from the profile
    assert "2.500 not met" in bad and "| 0.100 not met |" in bad and "-0.075 not met" in bad
    assert bad.rstrip().endswith("| no |")
    # each row names its baseline; the baseline is not itself a row checked against the targets
    assert good.startswith("| good | w/o FT + safety selection | 2 |")
    assert not any(line.startswith("| w/o FT") for line in lines)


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
    assert "### aggressive, highway (200 episodes of 20 s per planner, code `abc1234`)" in text
    assert md.read_text().strip() == text.strip()
    assert "merge.json: not run" in capsys.readouterr().err


def test_check_targets_kinds_missing_and_nan():
    """Each kind of target: every seed and the interval, the pooled rate and its upper bound, the move over
    the baseline; a NaN or absent figure is not met."""
    from trajhf_rl.experiments.targets import check_targets

    pooled = {"count": 3, "episodes": 100, "rate": 0.03, "low": 0.01, "high": 0.085}
    figs = {
        "delta_speed": {"mean": 2.5, "ci95": 0.4, "per_seed": [2.1, 2.4, 1.9]},  # one seed under 2.0
        "delta_headway": {"mean": -0.6, "ci95": 0.7, "per_seed": [-0.5, -0.6, -0.7]},  # interval holds 0
        "collision_rate": {"mean": 0.03, "ci95": 0.01, "pooled": pooled},
        "pdms": {"mean": 0.95, "ci95": 0.01, "per_seed": [0.95]},
        "baseline": {"pdms": 0.955, "collision_rate": 0.025, "offroad_rate": 0.0},
        "lane_change_move": {"mean": float("nan"), "ci95": float("nan")},
    }  # offroad_rate absent
    got = check_targets(figs, "aggressive")
    assert [c["met"] for c in got] == [False, False, False, False, True, False, True, False]
    assert [c["measured"] for c in got] == [True, True, True, True, True, False, True, False]
    assert got[4]["value"] == pytest.approx(0.005) and got[6]["value"] == pytest.approx(-0.005)
    figs["delta_speed"]["per_seed"] = [2.1, 2.4, 3.0]
    assert check_targets(figs, "aggressive")[0]["met"]
    slower = {"delta_speed": {"mean": -2.0, "ci95": 0.3}}
    assert check_targets(slower, "defensive")[0]["met"]
    assert not check_targets({"delta_speed": {"mean": -2.0, "ci95": 2.5}}, "defensive")[0]["met"]  # holds 0
    assert check_targets(figs, "user-style") == []
