import numpy as np
import pytest

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.highway import generate_highway, parse_style_mixture
from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile
from trajhf_rl.data.schema import SceneSchema, validate
from trajhf_rl.keys import SCENE


def test_scenes_follow_schema(highway_scenes):
    scenes, meta = highway_scenes
    td = stack_scenes(scenes, SceneSchema())
    validate(td)
    assert td.batch_size[0] == 16
    # the ego drives forward: the future x grows, and the history lies behind
    fut = td["future"]
    assert (fut[:, 1:, 0] > fut[:, :-1, 0]).all()
    hist, hm = td["ego", "history"], td["ego", "history_mask"]
    assert hm.all() and (hist[..., 0] < 0).all()
    assert (td["ego", "state"][:, 0] > 5).all()
    assert td["agents", "mask"].any(-1).all()  # traffic around
    assert td["map", "lanes_mask"].any(-1).sum(-1).min() >= 2
    bev = td["bev"].float()
    assert (bev[:, 0] > 0).float().mean() > 0.2  # drivable area present
    assert (bev[:, 4] > 0).any(-1).any(-1).all()  # the ego is drawn
    assert meta["styles"] == ["normal"]


def test_seeded_and_independent_of_workers():
    suite = ScenarioSuite.load("highway")
    style = [(StyleProfile.load("aggressive"), 1.0)]
    a, _ = generate_highway(style, suite, 8, seed=11, workers=1, progress=False)
    b, _ = generate_highway(style, suite, 8, seed=11, workers=2, progress=False)
    c, _ = generate_highway(style, suite, 8, seed=12, workers=1, progress=False)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[SCENE.future], y[SCENE.future])
        np.testing.assert_array_equal(x[SCENE.bev], y[SCENE.bev])
    assert not np.allclose(a[0][SCENE.future], c[0][SCENE.future])


def test_styles_separate_in_speed():
    suite = ScenarioSuite.load("highway")
    speeds = {}
    for name in ("aggressive", "defensive"):
        sc, _ = generate_highway([(StyleProfile.load(name), 1.0)], suite, 12, seed=5, progress=False)
        speeds[name] = np.median([s[SCENE.ego_state][0] for s in sc])
    assert speeds["aggressive"] > speeds["defensive"] + 3.0


def test_mixture_parsing_and_labels():
    assert parse_style_mixture("normal:0.7, aggressive:0.3") == [("normal", 0.7), ("aggressive", 0.3)]
    assert parse_style_mixture("defensive") == [("defensive", 1.0)]
    with pytest.raises(ValueError, match="weight of 'normal' must be > 0"):
        parse_style_mixture("normal:0")
    styles = [(StyleProfile.load("normal"), 0.5), (StyleProfile.load("defensive"), 0.5)]
    sc, meta = generate_highway(styles, ScenarioSuite.load("highway"), 16, seed=2, progress=False)
    labels = {int(s[SCENE.style]) for s in sc}
    assert labels <= {0, 1} and meta["styles"] == ["normal", "defensive"]


def test_merge_suite_runs():
    sc, _ = generate_highway(
        [(StyleProfile.load("normal"), 1.0)], ScenarioSuite.load("merge"), 2, seed=0, progress=False
    )
    validate(stack_scenes(sc, SceneSchema()))


def test_counterfactual_with_the_same_profile_reproduces_the_future():
    from trajhf_rl.keys import PREF

    same = StyleProfile.load("aggressive")
    sc, meta = generate_highway(
        [(same, 1.0)], ScenarioSuite.load("highway"), 4, seed=0, progress=False, counterfactual=same
    )
    for s in sc:
        np.testing.assert_array_equal(s[SCENE.future], s[PREF.counterfactual])
    other, _ = generate_highway(
        [(same, 1.0)],
        ScenarioSuite.load("highway"),
        4,
        seed=0,
        progress=False,
        counterfactual=StyleProfile.load("normal"),
    )
    assert all(np.abs(a[SCENE.future] - b[PREF.counterfactual]).max() > 1.0 for a, b in zip(sc, other, strict=True))
    assert meta["counterfactual"] == "aggressive"


def test_switch_episode_keeps_the_normal_past_and_takes_the_styled_fork():
    """normal>aggressive: the same history as a normal episode of the same seed, that episode's future as
    the counterfactual, and the fork of an aggressive ego (what `--counterfactual aggressive` rolls out)
    as the future."""
    from trajhf_rl.data.highway import split_switch
    from trajhf_rl.keys import PREF

    suite = ScenarioSuite.load("highway")
    normal, aggr = StyleProfile.load("normal"), StyleProfile.load("aggressive")
    sw, meta = generate_highway([(aggr, 1.0, normal)], suite, 4, seed=5, progress=False)
    ref, _ = generate_highway([(normal, 1.0)], suite, 4, seed=5, progress=False, counterfactual=aggr)
    for s, r in zip(sw, ref, strict=True):
        np.testing.assert_array_equal(s[SCENE.ego_history], r[SCENE.ego_history])
        np.testing.assert_array_equal(s[SCENE.ego_state], r[SCENE.ego_state])
        np.testing.assert_array_equal(s[PREF.counterfactual], r[SCENE.future])
        np.testing.assert_array_equal(s[SCENE.future], r[PREF.counterfactual])
    assert any(np.abs(s[SCENE.future] - s[PREF.counterfactual]).max() > 0.5 for s in sw)
    assert meta["styles"] == ["normal>aggressive"] and meta["switch"]
    assert split_switch("normal>defensive") == ("normal", "defensive")
    with pytest.raises(ValueError, match="HISTORY>FUTURE"):
        split_switch("normal>")
