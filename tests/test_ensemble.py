"""The vectorized ensemble equals E independent torch.nn MLPs, forward and through a train step."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from stqe.agent import make_adam
from stqe.losses import ensemble_mse
from stqe.nn import EnsembleCritic, EnsembleLinear, EnsembleMLP

E, IN, HIDDEN, OUT, B = 3, 5, [7, 6], 4, 9


def _reference_mlps(ens: EnsembleMLP) -> list[nn.Sequential]:
    """E separate nn.Linear/ReLU stacks; member e's nn.Linear has weight W_e.T and bias b_e."""
    nets = []
    for e in range(ens.layers[0].members):
        layers: list[nn.Module] = []
        for i, lin in enumerate(ens.layers):
            ref = nn.Linear(lin.in_features, lin.out_features)
            with torch.no_grad():
                ref.weight.copy_(lin.weight[e].T)
                ref.bias.copy_(lin.bias[e, 0])
            layers.append(ref)
            if i < len(ens.layers) - 1:
                layers.append(nn.ReLU())
        nets.append(nn.Sequential(*layers))
    return nets


@pytest.fixture
def ens() -> EnsembleMLP:
    torch.manual_seed(0)
    return EnsembleMLP(E, IN, HIDDEN, OUT)


def test_members_are_initialised_independently(ens):
    w = ens.layers[0].weight
    assert w.shape == (E, IN, HIDDEN[0])
    assert ens.layers[0].bias.shape == (E, 1, HIDDEN[0])
    assert not torch.equal(w[0], w[1])
    bound = 1.0 / IN**0.5  # nn.Linear's default range
    assert w.abs().max() <= bound


def test_forward_shared_input_equals_loop_of_nn_linear_mlps(ens):
    x = torch.randn(B, IN)
    out = ens(x)
    assert out.shape == (E, B, OUT)
    for e, net in enumerate(_reference_mlps(ens)):
        torch.testing.assert_close(out[e], net(x), rtol=1e-5, atol=1e-6)


def test_forward_per_member_input_equals_loop_of_nn_linear_mlps(ens):
    x = torch.randn(E, B, IN)
    out = ens(x)
    assert out.shape == (E, B, OUT)
    for e, net in enumerate(_reference_mlps(ens)):
        torch.testing.assert_close(out[e], net(x[e]), rtol=1e-5, atol=1e-6)
    # Member e only sees its own slice of the input.
    x2 = x.clone()
    x2[1] += 1.0
    out2 = ens(x2)
    torch.testing.assert_close(out2[[0, 2]], out[[0, 2]])
    assert not torch.allclose(out2[1], out[1])


def test_member_subset_equals_slicing_the_full_output(ens):
    x = torch.randn(B, IN)
    full = ens(x)
    members = torch.tensor([2, 0])
    torch.testing.assert_close(ens(x, members), full[members])
    torch.testing.assert_close(ens(x, torch.tensor([1])), full[1:2])
    # Per-member input for the chosen subset only.
    xs = torch.randn(2, B, IN)
    sub = ens(xs, members)
    ref = _reference_mlps(ens)
    torch.testing.assert_close(sub[0], ref[2](xs[0]), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sub[1], ref[0](xs[1]), rtol=1e-5, atol=1e-6)


def test_ensemble_linear_single_layer_matches_nn_linear():
    torch.manual_seed(1)
    lin = EnsembleLinear(4, 3, 2)
    x = torch.randn(6, 3)
    out = lin(x)
    for e in range(4):
        ref = nn.Linear(3, 2)
        with torch.no_grad():
            ref.weight.copy_(lin.weight[e].T)
            ref.bias.copy_(lin.bias[e, 0])
        torch.testing.assert_close(out[e], ref(x))


def test_critic_forward_concatenates_obs_and_action():
    torch.manual_seed(2)
    critic = EnsembleCritic(obs_dim=3, act_dim=2, members=4, outputs=5, hidden=[8, 8])
    obs, act = torch.randn(B, 3), torch.randn(B, 2)
    q = critic(obs, act)
    assert q.shape == (4, B, 5)
    for e, net in enumerate(_reference_mlps(critic.online)):
        torch.testing.assert_close(q[e], net(torch.cat([obs, act], -1)), rtol=1e-5, atol=1e-6)
    # The target starts as an exact copy and a subset pass slices it.
    torch.testing.assert_close(critic.target_values(obs, act), q.detach(), rtol=0, atol=0)
    members = torch.tensor([3, 1])
    torch.testing.assert_close(critic.target_values(obs, act, members), q.detach()[members])


def test_target_parameters_are_frozen_and_separate():
    critic = EnsembleCritic(3, 1, 2, 1, [8])
    assert all(not p.requires_grad for p in critic.target.parameters())
    assert all(p.requires_grad for p in critic.online.parameters())
    online_ids = {id(p) for p in critic.online_parameters()}
    assert online_ids.isdisjoint(id(p) for p in critic.target.parameters())
    assert len(online_ids) == len(list(critic.online.parameters()))
    obs, act = torch.randn(4, 3), torch.randn(4, 1)
    assert not critic.target_values(obs, act).requires_grad
    critic(obs, act).sum().backward()
    assert all(p.grad is None for p in critic.target.parameters())


def test_polyak_update_is_a_convex_combination():
    torch.manual_seed(3)
    critic = EnsembleCritic(3, 1, 3, 2, [8, 8]).double()
    with torch.no_grad():
        for p in critic.online.parameters():
            p.add_(torch.randn_like(p))
    online_before = [p.detach().clone() for p in critic.online.parameters()]
    target_before = [p.detach().clone() for p in critic.target.parameters()]
    tau = 0.005
    critic.polyak_update(tau)
    for t0, o0, t1, o1 in zip(
        target_before,
        online_before,
        critic.target.parameters(),
        critic.online.parameters(),
        strict=True,
    ):
        assert torch.equal(o1, o0)  # the online network is untouched
        assert not torch.equal(t1, t0)
        torch.testing.assert_close(t1, (1 - tau) * t0 + tau * o0, rtol=0, atol=1e-15)


def test_polyak_update_with_tau_1_copies_and_with_tau_0_keeps():
    torch.manual_seed(4)
    critic = EnsembleCritic(3, 1, 2, 1, [8])
    with torch.no_grad():
        for p in critic.online.parameters():
            p.add_(1.0)
    before = [p.detach().clone() for p in critic.target.parameters()]
    critic.polyak_update(0.0)
    assert all(torch.equal(a, b) for a, b in zip(before, critic.target.parameters(), strict=True))
    critic.polyak_update(1.0)
    for t, o in zip(critic.target.parameters(), critic.online.parameters(), strict=True):
        assert torch.equal(t, o)


def test_ensemble_mse_is_the_sum_of_member_mses():
    q = torch.randn(E, B, OUT)
    y = torch.randn(B, 1)
    expected = sum(nn.functional.mse_loss(q[e], y.expand(B, OUT)) for e in range(E))
    torch.testing.assert_close(ensemble_mse(q, y), expected)


@pytest.mark.parametrize("shared_input", [True, False])
def test_training_step_parity_one_adam_vs_one_adam_per_member(shared_input):
    """Vectorized: one Adam (the agent's make_adam) on Σ_e MSE_e. Loop: E nn.Sequential, each
    with its own torch.optim.Adam on its own MSE. Several steps, so Adam's moments matter."""
    torch.manual_seed(5)
    ens = EnsembleMLP(E, IN, [16, 16], OUT)
    refs = _reference_mlps(ens)
    start = copy.deepcopy(ens.state_dict())
    lr = 1e-2
    opt = make_adam(list(ens.parameters()), lr)
    ref_opts = [torch.optim.Adam(net.parameters(), lr=lr) for net in refs]
    for step in range(4):
        x = torch.randn(B, IN) if shared_input else torch.randn(E, B, IN)
        y = torch.randn(B, 1)
        loss = ensemble_mse(ens(x), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ref_total = 0.0
        for e, (net, o) in enumerate(zip(refs, ref_opts, strict=True)):
            xe = x if shared_input else x[e]
            le = nn.functional.mse_loss(net(xe), y.expand(B, OUT))
            o.zero_grad(set_to_none=True)
            le.backward()
            o.step()
            ref_total += le.item()
        assert loss.item() == pytest.approx(ref_total, rel=1e-5), step
        for i, lin in enumerate(ens.layers):
            for e, net in enumerate(refs):
                ref_lin = net[2 * i]
                torch.testing.assert_close(lin.weight[e].T, ref_lin.weight, rtol=0, atol=1e-6)
                torch.testing.assert_close(lin.bias[e, 0], ref_lin.bias, rtol=0, atol=1e-6)
    # The step really moved the weights (the comparison above is not vacuous).
    assert not torch.allclose(ens.layers[0].weight, start["layers.0.weight"], atol=1e-3)
