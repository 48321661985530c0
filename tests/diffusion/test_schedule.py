import math

import pytest
import torch

from trajhf_rl.diffusion.schedule import DDPMSchedule, cosine_betas, gaussian_log_prob


@pytest.mark.parametrize("kind", ["cosine", "linear"])
def test_schedule_shapes_and_monotone(kind):
    s = DDPMSchedule(T=10, kind=kind)
    assert s.betas.shape == (11,) and s.abar[0] == 1.0
    assert (s.betas[1:] > 0).all() and (s.betas <= 0.999).all()
    assert (s.abar[1:] < s.abar[:-1]).all()
    assert s.abar[10] < 0.05  # x_T is nearly pure noise


def test_cosine_matches_formula():
    T, sv = 10, 0.008
    f = [math.cos(((t / T) + sv) / (1 + sv) * math.pi / 2) ** 2 for t in range(T + 1)]
    expected = [min(1 - f[t] / f[t - 1], 0.999) for t in range(1, T + 1)]
    assert cosine_betas(T).tolist() == pytest.approx(expected, rel=1e-5)


def test_posterior_mean_and_variance_closed_form():
    # q(x_{t-1} | x_t, x_0) from Bayes: product of N(x_{t-1}; sqrt(abar_{t-1}) x0, 1 - abar_{t-1}) and
    # N(x_t; sqrt(alpha_t) x_{t-1}, beta_t)
    s = DDPMSchedule(T=10)
    x0, xt = torch.tensor([0.7]), torch.tensor([-0.3])
    for t in range(1, 11):
        ab_prev, alpha, beta = s.abar_prev[t].double(), s.alphas[t].double(), s.betas[t].double()
        prec = 1 / (1 - ab_prev) + alpha / beta if t > 1 else None
        tt = torch.tensor([t])
        mu = s.posterior_mean(x0, xt, tt).double()
        if t == 1:
            assert mu.item() == pytest.approx(x0.item(), abs=1e-5)  # abar_0 = 1: the posterior is x0
            assert s.posterior_var[1].item() == pytest.approx(0.0, abs=1e-7)
            continue
        var = 1 / prec
        mean = var * (ab_prev.sqrt() * x0.double() / (1 - ab_prev) + alpha.sqrt() * xt.double() / beta)
        assert mu.item() == pytest.approx(mean.item(), rel=1e-4)
        assert s.posterior_var[t].item() == pytest.approx(var.item(), rel=1e-4)


def test_eps_round_trip():
    s = DDPMSchedule(T=10)
    x0, eps = torch.randn(4, 8, 2), torch.randn(4, 8, 2)
    t = torch.tensor([1, 3, 7, 10])
    xt = s.q_sample(x0, t, eps)
    torch.testing.assert_close(s.predict_x0(xt, t, eps), x0, atol=1e-4, rtol=1e-4)
    # the reverse mean with the true eps is the posterior mean given the true x0
    torch.testing.assert_close(s.reverse_mean(xt, t, eps), s.posterior_mean(x0, xt, t), atol=1e-4, rtol=1e-4)


def test_std_floor_and_variance_choice():
    s = DDPMSchedule(T=10)
    assert s.step_std(torch.tensor([1])).item() == pytest.approx(0.0, abs=1e-6)
    assert s.step_std(torch.tensor([1]), floor=0.1).item() == pytest.approx(0.1)
    b = DDPMSchedule(T=10, variance="beta")
    assert b.step_std(torch.tensor([4])).item() == pytest.approx(b.betas[4].sqrt().item())
    with pytest.raises(ValueError, match="diffusion steps must be integers in"):
        s.q_sample(torch.zeros(1, 8, 2), torch.tensor([11]), torch.zeros(1, 8, 2))


def test_log_prob_matches_torch_normal():
    x, mean = torch.randn(3, 8, 2), torch.randn(3, 8, 2)
    std = torch.rand(3, 8, 2) + 0.1
    ref = torch.distributions.Normal(mean, std).log_prob(x)
    torch.testing.assert_close(gaussian_log_prob(x, mean, std, "sum"), ref.sum((-1, -2)))
    torch.testing.assert_close(gaussian_log_prob(x, mean, std, "mean"), ref.mean((-1, -2)))
    # closed form at x = mean with std = 1: -16/2 log(2 pi)
    lp = gaussian_log_prob(mean, mean, torch.ones_like(mean), "sum")
    torch.testing.assert_close(lp, torch.full((3,), -8 * math.log(2 * math.pi)))
    with pytest.raises(ValueError, match="reduction must be"):
        gaussian_log_prob(x, mean, std, "max")
