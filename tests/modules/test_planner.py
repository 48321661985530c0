import json

import pytest
import torch

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema, SchemaError
from trajhf_rl.diffusion.actions import ActionNormalizer, trajectory_to_actions
from trajhf_rl.modules.denoiser import DenoiserConfig
from trajhf_rl.modules.encoders import EncoderConfig
from trajhf_rl.modules.planner import CheckpointError, DiffusionPlanner, PlannerConfig, RegressionPlanner, load_planner


@pytest.fixture(scope="module")
def scenes(highway_scenes):
    return stack_scenes(highway_scenes[0], SceneSchema())


def make(scenes, head="diffusion"):
    torch.manual_seed(0)
    cfg = PlannerConfig(head=head, encoder=EncoderConfig(dim=32), denoiser=DenoiserConfig(dim=32, depth=2, heads=2))
    norm = ActionNormalizer.fit(trajectory_to_actions(scenes["future"]))
    cls = DiffusionPlanner if head == "diffusion" else RegressionPlanner
    return cls(cfg, SceneSchema(), norm)


def test_sample_shapes_and_seeded(scenes):
    p = make(scenes)
    a = p.sample(scenes[:4], k=5, generator=torch.Generator().manual_seed(1), return_chain=True)
    b = p.sample(scenes[:4], k=5, generator=torch.Generator().manual_seed(1), return_chain=True)
    c = p.sample(scenes[:4], k=5, generator=torch.Generator().manual_seed(2))
    assert a["samples"].shape == (4, 5, 8, 3) and a["chain"].shape == (4, 5, 11, 8, 2)
    assert a["chain_log_prob"].shape == (4, 5, 10)
    assert torch.equal(a["samples"], b["samples"]) and not torch.equal(a["samples"], c["samples"])
    torch.testing.assert_close(a["chain"][:, :, -1], a["actions"])


def test_shared_noise_and_reused_conditions(scenes):
    p = make(scenes)
    out = p.sample(scenes[:2], k=4, generator=torch.Generator().manual_seed(0), return_chain=True, shared_noise=True)
    x_t = out["chain"][:, :, 0]
    assert torch.equal(x_t[:, 0], x_t[:, 3]) and not torch.equal(out["samples"][:, 0], out["samples"][:, 3])
    cond = p.encode(scenes[:2])
    r1 = p.sample(scenes[:2], k=3, generator=torch.Generator().manual_seed(5))
    r2 = p.sample(scenes[:2], k=3, generator=torch.Generator().manual_seed(5), cond=cond)
    torch.testing.assert_close(r1["samples"], r2["samples"])


def test_chain_log_prob_matches_step_density(scenes):
    p = make(scenes)
    out = p.sample(scenes[:3], k=2, generator=torch.Generator().manual_seed(0), return_chain=True, std_floor=0.1)
    cond = p.encode(scenes[:3])
    chain = out["chain"]
    for i, step in enumerate(range(10, 0, -1)):
        t = torch.full((3, 2), step)
        lp = p.log_prob(chain[:, :, i + 1], chain[:, :, i], t, cond, std_floor=0.1)
        torch.testing.assert_close(lp, out["chain_log_prob"][..., i], atol=1e-4, rtol=1e-5)


def test_eps_loss_decreases_when_trained(scenes):
    p = make(scenes)
    opt = torch.optim.Adam(p.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    batch = scenes[:8]
    first = p.eps_loss(batch, generator=torch.Generator().manual_seed(9)).mean().item()
    for _ in range(60):
        loss = p.eps_loss(batch, generator=g).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = p.eps_loss(batch, generator=torch.Generator().manual_seed(9)).mean().item()
    assert after < 0.6 * first


def test_regression_loss_decreases(scenes):
    p = make(scenes, "regression")
    opt = torch.optim.Adam(p.parameters(), lr=3e-3)
    first = p.regression_loss(scenes).mean().item()
    for _ in range(40):
        loss = p.regression_loss(scenes).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert p.regression_loss(scenes).mean().item() < 0.5 * first
    assert p.plan(scenes)["plan"].shape == (16, 8, 3)


def test_plan_and_forward_td(scenes):
    p = make(scenes)
    td = scenes[:3].clone()
    p(td, k=4, generator=torch.Generator().manual_seed(0))
    assert td["planner", "plan"].shape == (3, 8, 3)
    assert td["planner", "samples"].shape == (3, 4, 8, 3)
    torch.testing.assert_close(td["planner", "cluster_weights"].sum(-1), torch.ones(3))


def test_checkpoint_round_trip_and_errors(scenes, tmp_path):
    p = make(scenes)
    p.save_pretrained(tmp_path / "m")
    q = load_planner(tmp_path / "m")
    a = p.sample(scenes[:2], k=2, generator=torch.Generator().manual_seed(3))
    b = q.sample(scenes[:2], k=2, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a["samples"], b["samples"])
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    bad = dict(cfg, schema_version=0)
    (tmp_path / "m" / "config.json").write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="scene schema version 0"):
        load_planner(tmp_path / "m")
    wrong = dict(cfg)
    wrong["normalizer"] = {"mean": [[0.0, 0.0]] * 8, "std": [[9.0, 9.0]] * 8}
    (tmp_path / "m" / "config.json").write_text(json.dumps(wrong))
    with pytest.raises(CheckpointError, match="normaliser in config.json does not match"):
        load_planner(tmp_path / "m")
    short = dict(cfg)
    short["normalizer"] = {"mean": [[0.0, 0.0]] * 6, "std": [[1.0, 1.0]] * 6}
    (tmp_path / "m" / "config.json").write_text(json.dumps(short))
    with pytest.raises(CheckpointError, match="normaliser horizon 6"):
        load_planner(tmp_path / "m")
    with pytest.raises(CheckpointError, match="not a planner checkpoint"):
        load_planner(tmp_path)


def test_bad_scene_batch_is_named(scenes):
    p = make(scenes)
    bad = scenes[:2].clone()
    bad["ego", "state"][1, 0] = float("nan")
    with pytest.raises(SchemaError, match=r"planner input: key 'ego.state': non-finite value at batch index \(1,\)"):
        p.sample(bad, k=2)
    small = scenes[:2].clone()
    small["bev"] = small["bev"][..., :40, :]
    with pytest.raises(SchemaError, match="key 'bev': shape"):
        p.plan(small)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda d: (d / "model.safetensors").write_bytes(b""), "model.safetensors: not a readable safetensors file"),
        (lambda d: (d / "model.safetensors").write_bytes(b"\x13" * 999), "not a readable safetensors file"),
        (
            lambda d: (d / "model.safetensors").write_bytes((d / "model.safetensors").read_bytes()[:500]),
            "not a readable safetensors file",
        ),
        (lambda d: (d / "config.json").write_text("{\n"), r"config.json: not valid JSON"),
        (lambda d: (d / "config.json").write_text("[]"), r"config.json: expected a JSON object"),
        (
            lambda d: (d / "config.json").write_text(
                json.dumps({k: v for k, v in json.loads((d / "config.json").read_text()).items() if k != "planner"})
            ),
            "field 'planner' missing",
        ),
    ],
)
def test_damaged_checkpoints_are_named(scenes, tmp_path, damage, message):
    make(scenes).save_pretrained(tmp_path / "m")
    damage(tmp_path / "m")
    with pytest.raises(CheckpointError, match=message):
        load_planner(tmp_path / "m")


def test_weights_of_another_size_and_a_reward_model_are_refused(scenes, tmp_path):
    make(scenes).save_pretrained(tmp_path / "m")
    torch.manual_seed(0)
    big = DiffusionPlanner(
        PlannerConfig(encoder=EncoderConfig(dim=48), denoiser=DenoiserConfig(dim=48, depth=2, heads=2)),
        SceneSchema(),
        ActionNormalizer.fit(trajectory_to_actions(scenes["future"])),
    )
    big.save_pretrained(tmp_path / "big")
    (tmp_path / "m" / "model.safetensors").write_bytes((tmp_path / "big" / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match=r"model.safetensors: weights do not fit .*wrong shape"):
        load_planner(tmp_path / "m")
    cfg = json.loads((tmp_path / "big" / "config.json").read_text())
    (tmp_path / "big" / "config.json").write_text(json.dumps({**cfg, "trajhf_rl_model": "RewardModel"}))
    with pytest.raises(CheckpointError, match="this is a reward-model checkpoint, not a planner checkpoint"):
        load_planner(tmp_path / "big")


def test_copy_planner_sets_the_inference_and_bad_fields_are_named(tmp_path, highway_scenes):
    import json

    from tests.conftest import tiny_planner

    from trajhf_rl.data.dataset import stack_scenes
    from trajhf_rl.data.schema import SceneSchema
    from trajhf_rl.modules.checkpoint import CheckpointError
    from trajhf_rl.modules.planner import copy_planner, load_planner, saved_safety_select
    from trajhf_rl.modules.safety_select import SafetySelectedPlanner

    scenes = stack_scenes(highway_scenes[0], SceneSchema())
    tiny_planner(scenes).save_pretrained(tmp_path / "pre")
    assert saved_safety_select(tmp_path / "pre") is None
    copy_planner(tmp_path / "pre", tmp_path / "base", safety_select=["collision", "ttc"])
    assert saved_safety_select(tmp_path / "base") == ("collision", "ttc")
    loaded = load_planner(tmp_path / "base")
    assert isinstance(loaded, SafetySelectedPlanner) and loaded.term_names == ("collision", "ttc")
    bare = load_planner(tmp_path / "pre")
    for k, v in bare.state_dict().items():  # the same weights
        assert torch.equal(loaded.planner.state_dict()[k], v)
    f = tmp_path / "base" / "config.json"
    cfg = json.loads(f.read_text())
    cfg["inference"] = {"safety_select": "collision"}
    f.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"config.json: field 'inference.safety_select' must be a list"):
        load_planner(tmp_path / "base")
    cfg["inference"] = ["collision"]
    f.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"config.json: field 'inference' must be an object .*got list"):
        load_planner(tmp_path / "base")
    cfg["inference"] = {"safety_select": ["brakes"]}
    f.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"inference.safety_select: safety selection terms \['brakes'\]"):
        load_planner(tmp_path / "base")
    copy_planner(tmp_path / "pre", tmp_path / "fb", safety_select=True, fallback="brake")
    assert (
        load_planner(tmp_path / "fb").fallback == "brake"
        and load_planner(tmp_path / "fb", safety_select=True).fallback == "brake"
    )
    assert not isinstance(load_planner(tmp_path / "fb", safety_select=False), SafetySelectedPlanner)
    f = tmp_path / "fb" / "config.json"
    cfg = json.loads(f.read_text())
    cfg["inference"]["fallback"] = "swerve"
    f.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"config.json: field 'inference.fallback' must be one of \['brake'\]"):
        load_planner(tmp_path / "fb")
    with pytest.raises(ValueError, match="inference.fallback needs inference.safety_select"):
        copy_planner(tmp_path / "pre", tmp_path / "bad", safety_select=False, fallback="brake")
