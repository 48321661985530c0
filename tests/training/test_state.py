def test_make_optimizer_betas_are_adams_and_checked():
    import pytest
    import torch

    from trajhf_rl.training.state import make_optimizer

    lin = torch.nn.Linear(2, 1)
    opt = make_optimizer(lin.parameters(), lr=1e-3, betas=(0.5, 0.99))
    assert opt.param_groups[0]["betas"] == (0.5, 0.99)
    # momentum 0: the second step moves by lr * g / |g| of that step alone (Adam's bias-corrected form)
    opt = make_optimizer([torch.nn.Parameter(torch.zeros(1))], lr=0.1, betas=(0.0, 0.999))
    p = opt.param_groups[0]["params"][0]
    for g in (1.0, -1.0):
        p.grad = torch.tensor([g])
        before = p.detach().clone()
        opt.step()
        assert (p.detach() - before).item() == pytest.approx(-0.1 * g, rel=1e-3)
    with pytest.raises(ValueError, match="betas must lie in"):
        make_optimizer(lin.parameters(), lr=1e-3, betas=(1.0, 0.999))
