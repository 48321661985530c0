import numpy as np
import pytest

from trajhf_rl.evaluation.closed_loop_eval import profile_summary, style_oracle, style_table


def ep(seed, speed, headway, start=2):
    """An episode record: frames before ``start`` are the warm-up (never scored)."""
    speed = np.r_[np.full(start, 99.0), np.asarray(speed, float)]
    headway = np.r_[np.full(start, 0.01), np.asarray(headway, float)]
    return {"seed": seed, "start_frame": start, "speed": speed, "headway": headway}


def test_style_oracle_counts_the_episodes_that_move_toward_the_style():
    base = [ep(0, [22, 22], [2.0, 2.0]), ep(1, [22, 22], [2.0, 2.0]), ep(2, [22, 22], [2.0, 2.0])]
    style = [ep(0, [26, 26], [1.0, 1.0]), ep(1, [26, 26], [1.0, 1.0]), ep(2, [26, 26], [1.0, 1.0])]
    planner = [
        ep(0, [23, 25], [1.5, 1.5]),  # faster, shorter headway: toward in both
        ep(1, [21, 21], [1.0, 1.0]),  # slower (away), shorter headway (toward)
        ep(2, [24, 24], [np.nan, np.nan]),  # faster; no leader: judged on speed alone
    ]
    r = style_oracle(planner, style, base)
    assert r["episodes"] == 3
    assert r["toward_speed"] == pytest.approx(2 / 3)
    assert r["toward_headway"] == pytest.approx(1.0)  # over the 2 episodes with a leader
    assert r["toward_both"] == pytest.approx(2 / 3)
    assert r["delta_speed"] == pytest.approx(np.mean([2.0, -1.0, 2.0]))  # the warm-up's 99 m/s never counts
    assert r["delta_headway"] == pytest.approx(np.mean([-0.5, -1.0]))
    assert r["style_delta_speed"] == pytest.approx(4.0)
    # the same planner against a defensive target (slower, longer headways) moves away from it
    defensive = [ep(s, [18, 18], [3.0, 3.0]) for s in range(3)]
    d = style_oracle(planner, defensive, base)
    assert d["toward_speed"] == pytest.approx(1 / 3) and d["toward_headway"] == 0.0
    # the baseline itself never moves toward anything
    assert style_oracle(base, style, base)["toward_both"] == 0.0


def test_style_oracle_scores_the_frames_all_three_drove():
    base = [ep(0, [22, 22, 22, 22], [2, 2, 2, 2])]
    style = [ep(0, [26, 26, 26, 26], [1, 1, 1, 1])]
    crashed = [ep(0, [24, 24], [1.5, 1.5])]  # the planner's episode ended after 2 frames
    r = style_oracle(crashed, style, base)
    assert r["delta_speed"] == pytest.approx(2.0) and r["toward_both"] == 1.0


def test_style_oracle_rejects_runs_of_other_episodes():
    a = [ep(0, [22], [2])]
    with pytest.raises(ValueError, match="same episodes"):
        style_oracle(a, a + a, a)
    with pytest.raises(ValueError, match="seeds differ"):
        style_oracle(a, [ep(1, [22], [2])], a)


def test_style_table_and_profile_summary():
    runs = [ep(0, [20, 30], [0.5, 2.0])]
    s = profile_summary(runs)
    assert s["mean_speed"] == pytest.approx(25.0) and s["headway_share_under_1s"] == pytest.approx(0.5)
    o = style_oracle(runs, [ep(0, [31, 31], [0.4, 0.4])], [ep(0, [25, 25], [1.0, 1.0])])
    res = {
        "style": {
            "baseline": "the normal profile",
            "oracle": {"tiny": {"target": "aggressive", **o}},
            "profiles": {"aggressive": s},
        }
    }
    md = style_table(res)
    assert "| tiny | aggressive | 1 | +0.00 ± nan | +6.00 |" in md and "| aggressive | 1 | 25.00 |" in md
    assert style_table({}) == ""
