"""Part 3: implicit Q-learning (HOMEWORK.md section 3)."""

import copy

import torch

from conftest import random_batch


def test_part3a_expectile_loss_by_hand(student):
    loss = student.iql.expectile_loss(torch.tensor([1.0, -1.0]), 0.9)
    assert loss.shape == (2,), "elementwise: no mean"
    assert torch.allclose(loss, torch.tensor([0.9, 0.1])), "u > 0 weighs tau = 0.9, u < 0 weighs 1 - tau = 0.1"


def test_part3a_expectile_one_half_is_half_the_squared_error(student):
    u = torch.randn(4, 3)
    assert torch.allclose(student.iql.expectile_loss(u, 0.5), 0.5 * u ** 2)


def test_part3b_value_loss_sends_gradient_to_v_only(student):
    v = torch.tensor([0.0, 0.0], requires_grad=True)
    target_q = torch.tensor([1.0, -1.0], requires_grad=True)
    loss = student.iql.iql_value_loss(v, target_q.detach(), 0.7)
    assert loss.shape == () and abs(loss.item() - 0.5) < 1e-6, "mean(L_tau(target_q - v))"
    loss.backward()
    assert torch.allclose(v.grad, torch.tensor([-0.7, 0.3])), "u = target_q - v, not v - target_q"


def test_part3c_q_target_stops_at_terminals_only(student):
    next_v = torch.tensor([10.0, 10.0], requires_grad=True)
    y = student.iql.iql_q_target(torch.tensor([-1.0, 0.0]), torch.tensor([0.0, 1.0]), next_v, 0.9)
    assert torch.allclose(y, torch.tensor([8.0, 0.0])), "y = r + gamma (1 - terminal) V(s')"
    assert not y.requires_grad, "the TD target must carry no gradient"


def test_part3d_q_loss(student):
    q1, q2, y = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0])
    loss = student.iql.iql_q_loss(q1, q2, y)
    assert loss.shape == () and abs(loss.item() - 1.5) < 1e-6, "mean((q1 - y)^2) + mean((q2 - y)^2)"


def test_part3e_soft_update_in_place(student):
    target, source = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = [p.clone() for p in target.parameters()]
    weight = target.weight
    student.iql.soft_update(target, source, 0.25)
    assert target.weight is weight, "update the target's parameters in place"
    for old, new, src in zip(before, target.parameters(), source.parameters()):
        assert torch.allclose(new, 0.75 * old + 0.25 * src), "theta' <- (1 - tau) theta' + tau theta"
    assert not any(p.requires_grad and p.grad is not None for p in target.parameters())


def test_part3f_update_changes_every_network_and_targets_slowly(student):
    torch.manual_seed(0)
    agent = student.iql.IQL(4, 2, student.iql.IQLConfig(hidden=32))
    start = {name: [p.clone() for p in getattr(agent, name).parameters()]
             for name in ("value", "policy", "q", "q_target")}
    metrics = agent.update(random_batch())
    assert {"value_loss", "policy_loss", "q_loss"} <= set(metrics)
    for name in ("value", "policy", "q"):
        assert any(not torch.equal(p, s) for p, s in zip(getattr(agent, name).parameters(), start[name])), \
            f"IQL.update must take a gradient step on {name}"
    moved = sum((p - s).abs().sum() for p, s in zip(agent.q_target.parameters(), start["q_target"]))
    online = sum((p - s).abs().sum() for p, s in zip(agent.q.parameters(), start["q"]))
    assert 0 < moved < online, "the target critics follow the online ones by a soft update (tau = 0.005)"


def test_part3f_value_step_uses_the_target_critics(student):
    """With a huge expectile-regression step on V first, the actor's advantage must use the new V."""
    torch.manual_seed(0)
    agent = student.iql.IQL(4, 2, student.iql.IQLConfig(hidden=32))
    probe = copy.deepcopy(agent)
    batch = random_batch()
    with torch.no_grad():
        for p in probe.q.parameters():  # the online critics differ from the targets: V must ignore them
            p.add_(torch.randn_like(p))
    for p, q in zip(probe.q_target.parameters(), agent.q_target.parameters()):
        assert torch.equal(p, q)
    a = agent.update(batch)
    b = probe.update(batch)
    assert abs(a["value_loss"] - b["value_loss"]) < 1e-6, "V regresses on min(Q1', Q2') of the target critics"
