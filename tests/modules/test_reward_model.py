import json
import math

import pytest
import torch

from trajhf_rl.data.schema import SceneSchema, empty_scenes
from trajhf_rl.data.style_stats import plan_features
from trajhf_rl.envs.rewards import RewardModelReward
from trajhf_rl.modules.autoencoder import TrajectoryAutoencoder, autoencoder_loss, velocities
from trajhf_rl.modules.planner import CheckpointError
from trajhf_rl.modules.reward_model import RewardModel, RewardModelConfig, load_reward_model
from trajhf_rl.objectives.bradley_terry import BradleyTerryLoss, with_conditions
from trajhf_rl.preferences.pairs import train_autoencoder


def straight(v):
    t = torch.arange(1, 9.0) * 0.5
    return torch.stack([v * t, torch.zeros(8), torch.zeros(8)], -1)


def test_autoencoder_loss_closed_form():
    x_raw, x_c = straight(20.0)[None], straight(22.0)[None]
    # identity reconstruction: only the style term remains, |mean v_i - mean v_c|^2 = 2^2 (std equal, 0)
    assert autoencoder_loss(x_raw[..., :2], x_raw, x_c, delta=0.3).item() == pytest.approx(0.3 * 4.0, rel=1e-5)
    assert autoencoder_loss(x_c[..., :2], x_raw, x_c, delta=0.0).item() == pytest.approx(
        ((x_c - x_raw)[..., :2] ** 2).sum(-1).mean().item()
    )


def test_autoencoder_moves_velocity_statistics_toward_human():
    torch.manual_seed(0)
    v_raw = 20 + torch.randn(64)
    x_raw = torch.stack([straight(float(v)) for v in v_raw])
    x_c = torch.stack([straight(float(v) + 3.0) for v in v_raw])  # human drives 3 m/s faster
    ae, hist = train_autoencoder(x_raw, x_c, epochs=200, seed=0)
    assert hist[-1] < hist[0]
    with torch.no_grad():
        gap_before = (velocities(x_raw).mean(-2) - velocities(x_c).mean(-2)).norm(dim=-1).mean()
        gap_after = (velocities(ae(x_raw)).mean(-2) - velocities(x_c).mean(-2)).norm(dim=-1).mean()
    assert gap_after < 0.95 * gap_before  # the reconstruction term limits the shift by design
    assert TrajectoryAutoencoder()(torch.zeros(2, 8, 2)).shape == (2, 8, 2)


def tiny_rm():
    torch.manual_seed(0)
    return RewardModel(SceneSchema(), RewardModelConfig(dim=16, heads=2, hidden=32))


def test_bradley_terry_closed_form():
    class Fixed(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = lambda td: None

        def forward(self, td, traj, cond=None):
            return traj[:, 0, 0]  # reward = first x

    td = empty_scenes(2)
    td["pref", "chosen"] = torch.zeros(2, 8, 3)
    td["pref", "rejected"] = torch.zeros(2, 8, 3)
    td["pref", "chosen"][:, 0, 0] = torch.tensor([2.0, 0.5])  # r_c - r_i = 2, 0.5
    out = BradleyTerryLoss(Fixed(), margin=1.0)(td)
    exp_bt = (-math.log(1 / (1 + math.exp(-2.0))) - math.log(1 / (1 + math.exp(-0.5)))) / 2
    assert out["loss_bt"].item() == pytest.approx(exp_bt, rel=1e-5)
    assert out["loss_margin"].item() == pytest.approx((0 + 0.5) / 2)
    assert out["reward_accuracy"].item() == 1.0


def test_training_prefers_chosen_and_checkpoint_round_trip(tmp_path):
    rm = tiny_rm()
    td = empty_scenes(16)
    td["ego", "state"][:, 0] = 25.0
    td["pref", "chosen"] = torch.stack([straight(28.0)] * 16)
    td["pref", "rejected"] = torch.stack([straight(22.0)] * 16)
    loss = BradleyTerryLoss(rm)
    opt = torch.optim.Adam(rm.parameters(), lr=3e-3)
    for _ in range(30):
        out = loss(td)
        opt.zero_grad()
        (out["loss_bt"] + out["loss_margin"]).backward()
        opt.step()
    assert loss(td)["reward_accuracy"].item() == 1.0 and loss(td)["margin"].item() > 1.0
    rm.reward_mean.fill_(1.0)
    rm.reward_std.fill_(2.0)
    rm.save_pretrained(tmp_path / "rm")
    back = load_reward_model(tmp_path / "rm")
    td["trajectory"] = td["pref", "chosen"]
    raw = back(td, td["trajectory"])
    torch.testing.assert_close(RewardModelReward(back)(td), (raw - 1.0) / 2.0)
    torch.testing.assert_close(RewardModelReward(back, normalize=False)(td), raw)
    td["scene_uid"] = torch.arange(16) // 4  # groups of 4 rows share a scene: encoded once, same rewards
    torch.testing.assert_close(RewardModelReward(back, normalize=False)(td), raw, atol=1e-5, rtol=1e-5)
    with pytest.raises(CheckpointError, match="not a reward-model checkpoint"):
        load_reward_model(tmp_path)


def test_cached_conditions_give_the_same_loss_and_gradients_without_the_encoder():
    torch.manual_seed(0)
    rm = tiny_rm()
    td = empty_scenes(6)
    td["ego", "state"][:, 0] = torch.linspace(20.0, 30.0, 6)
    td["agents", "pose"] = torch.randn_like(td["agents", "pose"])
    td["pref", "chosen"] = torch.stack([straight(v) for v in torch.linspace(22.0, 30.0, 6).tolist()])
    td["pref", "rejected"] = torch.stack([straight(24.0)] * 6)
    for p in rm.encoder.parameters():
        p.requires_grad_(False)
    loss = BradleyTerryLoss(rm)
    ref = loss(td)
    (ref["loss_bt"] + ref["loss_margin"]).backward()
    ref_grads = [p.grad.clone() for p in rm.parameters() if p.requires_grad]
    rm.zero_grad()
    cached = with_conditions(rm.encoder, td, batch_size=4)  # two chunks
    assert ("pref", "cond") not in td.keys(True)  # the input is not modified
    calls = []
    rm.encoder.register_forward_hook(lambda *a: calls.append(1))
    out = loss(cached[torch.tensor([0, 1, 2, 3, 4, 5])])
    (out["loss_bt"] + out["loss_margin"]).backward()
    assert not calls  # the encoder did not run
    for k in ("loss_bt", "loss_margin", "margin"):
        torch.testing.assert_close(out[k], ref[k], atol=1e-5, rtol=1e-5)
    for g, p in zip(ref_grads, [p for p in rm.parameters() if p.requires_grad], strict=True):
        torch.testing.assert_close(p.grad, g, atol=1e-5, rtol=1e-5)
    # a row's cached condition belongs to its scene: a shuffled cache changes the rewards
    wrong = cached.clone()
    wrong["pref", "cond"] = cached["pref", "cond"][torch.tensor([5, 4, 3, 2, 1, 0])]
    assert not torch.allclose(loss.rewards(wrong)[0], loss.rewards(cached)[0])
    rm.encoder.norm.weight.requires_grad_(True)
    with pytest.raises(ValueError, match="trainable parameters"):
        with_conditions(rm.encoder, td)


def test_style_features_read_the_plan_statistics(tmp_path):
    """With style_features the head reads plan_features(scene, trajectory); old checkpoints (no
    ``style_features`` key) load without that path."""
    rm = tiny_rm()
    assert rm.cfg.style_features and rm.features is not None
    td = empty_scenes(4)
    td["ego", "state"][:, 0] = 20.0
    traj = torch.stack([straight(20.0), straight(20.0), straight(24.0), straight(24.0)])
    plain = RewardModel(SceneSchema(), RewardModelConfig(dim=16, heads=2, hidden=32, style_features=False))
    assert plain.features is None and plain(td, traj).shape == (4,)
    seen = {}
    rm.head.register_forward_hook(lambda mod, inp, out: seen.setdefault("input", inp[0]))
    rm(td, traj)
    expected = rm.features(plan_features(td, traj))
    assert seen["input"].shape == (4, 3 * 16)
    torch.testing.assert_close(seen["input"][:, 32:], expected)  # the head's last third: the style statistics
    plain.save_pretrained(tmp_path / "old")
    cfg_path = tmp_path / "old" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["reward_model"]["style_features"]  # a checkpoint written before the option existed
    cfg_path.write_text(json.dumps(cfg))
    back = load_reward_model(tmp_path / "old")
    assert back.features is None
    torch.testing.assert_close(back(td, traj), plain(td, traj))


def test_smooth_weight_penalises_a_rougher_correction():
    x_raw = straight(20.0)[None]
    x_c = x_raw.clone()
    shifted = x_raw[..., :2] + torch.tensor([1.0, 0.0])  # a constant shift: second differences 0 except at t = 0
    zigzag = x_raw[..., :2].clone()
    zigzag[..., 1] += torch.tensor([0.5, -0.5] * 4)  # same size of correction, alternating
    base = autoencoder_loss(zigzag, x_raw, x_c, 0.3)
    d2 = torch.diff(torch.cat([torch.zeros(1, 1, 2), zigzag - x_raw[..., :2]], -2), n=2, dim=-2)
    expected = base + 2.0 * d2.pow(2).sum(-1).mean(-1)
    torch.testing.assert_close(autoencoder_loss(zigzag, x_raw, x_c, 0.3, smooth_weight=2.0), expected)
    smooth_extra = autoencoder_loss(shifted, x_raw, x_c, 0.3, 2.0) - autoencoder_loss(shifted, x_raw, x_c, 0.3)
    rough_extra = autoencoder_loss(zigzag, x_raw, x_c, 0.3, 2.0) - base
    assert smooth_extra.item() == pytest.approx(2.0 * 1.0 / 7)  # only the step from 0 to the shift at t = 0
    assert rough_extra.item() > 5 * smooth_extra.item()
