"""The trade-off frontier of the comparison experiment (trajhf_rl.experiments.frontier): the check a run
exports at a bound, the row chosen on validation only, the verdict, and the section on a tiny pipeline."""

import pytest

from tests.experiments_drivers import load_driver
from trajhf_rl.experiments.frontier import chosen_check, verdict, with_ratios

CHECKS = [
    {"iteration": 0, "style": 5.0, "normal": 1.0, "test_style": 5.2, "test_normal_future": 2.0},
    {"iteration": 5, "style": 4.0, "normal": 1.1, "test_style": 3.0, "test_normal_future": 2.2},
    {"iteration": 10, "style": 3.0, "normal": 1.4, "test_style": 4.5, "test_normal_future": 3.0},
]


def test_the_exported_check_reads_validation_only():
    # iteration 10 has the best style-val figure but breaks 1.2x; at 1.5x it is chosen although its test
    # figure is worse than iteration 5's: no choice reads a test figure
    assert chosen_check(CHECKS, 1.2)["iteration"] == 5
    assert chosen_check(CHECKS, 1.5)["iteration"] == 10
    assert chosen_check(CHECKS, 1.0)["iteration"] == 0  # the pretrained weights are always eligible
    r = with_ratios(CHECKS)
    assert [c["normal_ratio"] for c in r] == pytest.approx([1.0, 1.1, 1.4])
    assert [c["test_ratio"] for c in r] == pytest.approx([1.0, 1.1, 1.5])


def test_recorded_driving_retention_is_the_normal_test_split():
    """Without a counterfactual future (recorded driving) the test ratio is the normal-driving test
    split's minADE to check 0's; with both, the normal-future figure is the one used."""
    recorded = [{k: v for k, v in c.items() if k != "test_normal_future"} for c in CHECKS]
    for c, n in zip(recorded, (0.5, 0.6, 1.0), strict=True):
        c["test_normal"] = n
    assert [c["test_ratio"] for c in with_ratios(recorded)] == pytest.approx([1.0, 1.2, 2.0])
    both = [{**c, "test_normal": n} for c, n in zip(CHECKS, (0.5, 0.6, 1.0), strict=True)]
    assert [c["test_ratio"] for c in with_ratios(both)] == pytest.approx([1.0, 1.1, 1.5])
    assert "test_ratio" not in with_ratios([{"iteration": 0, "style": 5.0, "normal": 1.0, "test_style": 5.2}])[0]


def _fam(name, mean, ci):
    return {"bounds": {"1.2": {"chosen": "x", "rows": {"x": {"name": name, "test_style": {"mean": mean, "ci95": ci}}}}}}


def test_verdict_needs_a_gap_larger_than_both_half_widths():
    figs = {"families": {"A": _fam("a", 3.0, 0.2), "B": _fam("b", 3.5, 0.2)}}
    v = verdict(figs, ["A", "B"], 1.2)
    assert v["beats"] is True and v["gap"] == pytest.approx(0.5) and v["half_widths"] == pytest.approx(0.4)
    figs["families"]["B"] = _fam("b", 3.3, 0.2)
    assert verdict(figs, ["A", "B"], 1.2)["beats"] is False  # 0.3 < 0.4
    figs["families"]["B"] = _fam("b", 2.0, 0.1)
    assert verdict(figs, ["A", "B"], 1.2)["beats"] is False  # B is better
    assert verdict(figs, ["A", "C"], 1.2) is None


def test_frontier_and_pooled_sections_on_a_tiny_pipeline(tiny_run, tmp_path):
    base = tiny_run[0]
    out = tmp_path / "anch"
    args = [
        "--config",
        str(load_driver("results").DEFAULT_CONFIG.with_name("anchored.yaml")),
        f"styles={{aggressive@i0: {{folder: {base}, style: aggressive}}, "
        f"aggressive@i1: {{folder: {base}, style: aggressive}}}}",
        f"out={out}",
        "seeds=1",
        "workers=1",
        "rows={rl: {name: DPGRPO tiny}, sl: {name: anchored SL tiny, objective: sl, "
        "set: {offline.steps: 2, offline.batch_size: 4, offline.anchor_scenes: 2}}}",
        "frontier.families={DPGRPO: [rl], anchored SL: [sl]}",
        "frontier.direct=[rl, sl]",
        "rl.online.iterations=2",
        "rl.online.num_scenes=2",
        "rl.online.group_size=2",
        "rl.grpo.regularizer_scenes=2",
        "rl.select.every=1",
        "rl.select.max_scenes=4",
        "evaluate.k=2",
        "evaluate.max_scenes=4",
    ]
    res = load_driver("results").main(args)
    fr = res["frontier"]["aggressive@highway"]
    assert set(fr["families"]) == {"DPGRPO", "anchored SL"}
    dp = fr["families"]["DPGRPO"]["bounds"]["1.2"]
    assert dp["chosen"] == "rl" and dp["rows"]["rl"]["test_style"]["n"] == 2  # one seed x two instances
    assert len(fr["verdicts"]) == 2 and fr["verdicts"][0]["a"] == "DPGRPO"
    d = fr["direct"]
    assert len(d["runs"]) == 2 and d["oracle"]["scenes"] == 8  # 4 scenes x 2 runs, pooled
    assert d["oracle"]["win_count"] + d["oracle"]["loss_count"] <= 8
    assert "anchored SL tiny" in res["pooled"]["aggressive@highway"]["style"]
    md = (out / "results.md").read_text()
    assert "### Trade-off frontier: aggressive, highway" in md and "Direct judgment, style oracle" in md
    assert "2 pipeline instances pooled" in md
    assert (out / "figures" / "frontier_aggressive_highway.png").is_file()
