"""A style that is not "faster or slower than normal", declared from outside the package (docs/howto.md,
"Add a style"): ``examples/styles/smooth.yaml`` brings its own mining rules and oracle statistics, found
through ``TRAJHF_STYLE_PATH``; the mining, the BOE oracle judge, the closed-loop oracle and the whole
pipeline use them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import TINY
from trajhf_rl.data.profiles import MiningRule, ProfileError, StyleProfile, available, style_rules
from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.evaluation.boe import style_oracle_judge
from trajhf_rl.evaluation.closed_loop_eval import style_oracle
from trajhf_rl.keys import PREF
from trajhf_rl.preferences.mining import highway_rules, ngsim_preference_scenarios

STYLES_DIR = Path(__file__).resolve().parents[1] / "examples" / "styles"


@pytest.fixture()
def user_styles(monkeypatch):
    monkeypatch.setenv("TRAJHF_STYLE_PATH", str(STYLES_DIR))
    return STYLES_DIR


def test_the_style_file_is_found_and_read(user_styles):
    assert "smooth" in available("styles") and "aggressive" in available("styles")
    assert StyleProfile.load("smooth").comfort_acc_max == 0.8
    rules = style_rules("smooth")
    assert rules.mining == (MiningRule("acc_abs", "lower", 0.1), MiningRule("jerk", "lower", 0.1))
    assert rules.oracle == {"acc_abs": 0.2, "jerk": 0.3}
    assert style_rules("aggressive").mining is None  # the built-in styles keep the built-in rules


@pytest.mark.parametrize(
    "section, message",
    [
        ("mining: [{statistic: comfort, direction: lower}]", r"mining\[0\]\.statistic must be one of speed"),
        ("mining: [{statistic: jerk, direction: down}]", r"mining\[0\]\.direction must be 'higher' or 'lower'"),
        ("mining: [{statistic: jerk, direction: lower, min_diff: -1}]", r"mining\[0\]\.min_diff must be >= 0"),
        ("mining: [{statistic: jerk, direction: lower, by: 2}]", r"mining\[0\]: unknown fields \['by'\]"),
        ("mining: {statistic: jerk}", "field 'mining' must be a non-empty list"),
        ("oracle: {jerk: 0}", r"oracle\.jerk must be a positive scale"),
        ("oracle: {comfort: 1.0}", r"oracle\.comfort: not a statistic"),
    ],
)
def test_bad_rules_name_the_file_and_field(tmp_path, section, message):
    path = tmp_path / "bad.yaml"
    path.write_text((STYLES_DIR / "smooth.yaml").read_text().split("mining:")[0] + section + "\n")
    with pytest.raises(ProfileError, match=message) as e:
        style_rules(str(path))
    assert str(path) in str(e.value)


def test_a_misspelt_section_is_refused(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text((STYLES_DIR / "smooth.yaml").read_text().replace("oracle:", "oracel:"))
    with pytest.raises(ProfileError, match=r"unknown fields \['oracel'\]"):
        StyleProfile.load(str(path))


def _accelerating(a: float, v0: float = 25.0) -> torch.Tensor:
    t = torch.arange(1, 9.0) * 0.5
    return torch.stack([v0 * t + 0.5 * a * t**2, torch.zeros(8), torch.zeros(8)], -1)


def test_highway_mining_uses_the_styles_rules(user_styles):
    td = empty_scenes(3)
    td["ego", "state"][:, 0] = 25.0
    td["ego", "history_mask"][:] = True
    # smooth future vs a hard-braking counterfactual / the same / a harder-accelerating future
    td["future"] = torch.stack([_accelerating(-0.3), _accelerating(0.0), _accelerating(2.0)])
    td.set(PREF.counterfactual, torch.stack([_accelerating(-2.0), _accelerating(0.0), _accelerating(0.5)]))
    keep, counts = highway_rules(td, "smooth")
    assert keep.tolist() == [True, False, False]
    assert counts["rule_acc_abs_lower"] == 1 and "rule_speed" not in counts
    keep_a, _ = highway_rules(td, "aggressive")  # the built-in speed rule: both futures faster than their
    assert keep_a.tolist() == [True, False, True]  # counterfactual, the harsh one included


def test_recorded_driving_mining_uses_quartiles(user_styles):
    n = 20
    td = empty_scenes(n)
    acc = torch.linspace(-2.0, 2.0, n)
    td["future"] = torch.stack([_accelerating(float(a)) for a in acc])
    td["ego", "state"][:, 0] = 25.0
    hit, counts, thr = ngsim_preference_scenarios(td, "smooth")
    assert "acc_abs_p25" in thr and "jerk_p25" in thr
    assert hit.any() and acc[hit].abs().max() < acc.abs().max()  # the gentlest scenes, not the harshest
    assert counts["rule_acc_abs_lower"] == int((acc.abs() < acc.abs().quantile(0.25)).sum())


def test_the_oracle_judge_compares_the_styles_statistics():
    td = empty_scenes(2)
    td["ego", "state"][:, 0] = 25.0
    td["future"] = torch.stack([_accelerating(0.0), _accelerating(0.0)])
    gentle, harsh = torch.stack([_accelerating(0.1)] * 2), torch.stack([_accelerating(1.5, v0=24.0)] * 2)
    h = style_oracle_judge(td, gentle, harsh, statistics={"acc_abs": 0.2})
    assert h.tolist() == [1, 1]
    assert style_oracle_judge(td, harsh, gentle, statistics={"acc_abs": 0.2}).tolist() == [-1, -1]


def test_the_closed_loop_oracle_measures_the_styles_statistics():
    def ep(v: np.ndarray) -> dict:
        return {"seed": 0, "start_frame": 0, "dt": 0.1, "speed": v, "headway": np.full(len(v), 1.5)}

    t = np.arange(50) * 0.1
    base = ep(25.0 + 2.0 * np.sin(3 * t))  # the baseline surges
    style = ep(25.0 + 0.2 * np.sin(3 * t))  # the profile is gentle
    toward, away = ep(25.0 + 1.0 * np.sin(3 * t)), ep(25.0 + 3.0 * np.sin(3 * t))
    r = style_oracle([toward], [style], [base], statistics={"acc_abs": 0.2, "jerk": 0.3})
    assert r["toward_acc_abs"] == 1.0 and r["toward_jerk"] == 1.0 and r["toward_statistics"] == 1.0
    assert r["delta_acc_abs"] < 0
    r = style_oracle([away], [style], [base], statistics={"acc_abs": 0.2, "jerk": 0.3})
    assert r["toward_statistics"] == 0.0 and r["delta_jerk"] > 0
    assert "toward_statistics" not in style_oracle([away], [style], [base])


def test_the_pipeline_runs_a_user_style(tmp_path, user_styles):
    from trajhf_rl.pipeline import run_pipeline

    out = tmp_path / "run"
    tiny = [a for a in TINY if not a.startswith("data.style_scenes")]
    res = run_pipeline(
        [
            "style=smooth",
            f"out={out}",
            *tiny,
            "data.style_scenes=100",
            "reward_model.disjoint=false",
            "closed_loop.episodes=0",
        ]
    )
    assert res["mining"]["kept"] > 0 and res["mining"]["rule_jerk_lower"] > 0  # mined by the file's rules
    row = res["splits"]["smooth"]
    finetuned = [k for k, v in row.items() if isinstance(v, dict) and "boe_oracle" in v]
    assert finetuned, row  # the finetuned planner is judged by the style's oracle against w/o FT
