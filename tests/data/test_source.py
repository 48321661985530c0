import pytest
import torch

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.data.source import MixedSceneSource, SceneSource
from trajhf_rl.keys import SCENE, STYLE_WEIGHT_KEY


def _scenes(n, offset):
    td = empty_scenes(n)
    td[SCENE.scene_id] = torch.arange(n) + offset  # tells the rows apart
    return td


def test_mixed_source_draws_the_share_from_each_and_marks_the_weight():
    pri, ext = _scenes(10, 0), _scenes(6, 100)
    src = MixedSceneSource(pri, ext, share=0.25, generator=torch.Generator().manual_seed(0))
    assert src.counts(16) == (12, 4) and src.counts(8) == (6, 2)
    scenes, ids = src(8)
    w = scenes[STYLE_WEIGHT_KEY]
    assert w.dtype == torch.float32 and w.tolist() == [1.0] * 6 + [0.0] * 2
    sid = scenes[SCENE.scene_id]
    assert (sid[:6] < 100).all() and (sid[6:] >= 100).all()
    # ids: primary rows, then len(primary) + extra rows; they find the same scenes again
    assert torch.equal(sid[:6], ids[:6]) and torch.equal(sid[6:] - 100, ids[6:] - 10)
    assert len(set(ids.tolist())) == 8  # distinct rows within a batch


def test_mixed_source_is_seeded_and_checks_its_inputs():
    pri, ext = _scenes(10, 0), _scenes(6, 100)
    a = MixedSceneSource(pri, ext, 0.5, torch.Generator().manual_seed(3))(4)[1]
    b = MixedSceneSource(pri, ext, 0.5, torch.Generator().manual_seed(3))(4)[1]
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match=r"share must be in \[0, 1\]"):
        MixedSceneSource(pri, ext, 1.5)
    with pytest.raises(ValueError, match="4 extra distinct scenes per batch from sources of 10 and 3"):
        MixedSceneSource(pri, _scenes(3, 100), 0.5)(8)
    lacking = _scenes(4, 100).exclude(SCENE.ego_size)
    with pytest.raises(ValueError, match="lack scene keys.*'ego', 'size'"):
        MixedSceneSource(pri, lacking, 0.5)


def test_mixed_source_keeps_the_keys_both_sources_hold():
    """D_p's own fields (its counterfactual future) are not in closed-loop states: a batch holds the common keys."""
    pri, ext = _scenes(6, 0), _scenes(6, 100)
    pri["pref", "counterfactual_future"] = torch.zeros(6, 8, 3)
    ext["closed_loop_only"] = torch.zeros(6)
    scenes, _ = MixedSceneSource(pri, ext, 0.5, torch.Generator().manual_seed(0))(4)
    keys = set(scenes.keys(True, True))
    assert ("pref", "counterfactual_future") not in keys and "closed_loop_only" not in keys
    assert SCENE.future in keys and STYLE_WEIGHT_KEY in keys
    assert MixedSceneSource(pri, ext, 0.5).store is None and SceneSource(pri).store is pri
