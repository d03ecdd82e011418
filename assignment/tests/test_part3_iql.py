"""Part 3: implicit Q-learning (HOMEWORK.md section 3)."""

import copy

import torch

from conftest import random_batch, transitions


def test_part3a_expectile_loss_by_hand(student):
    loss = student.iql.expectile_loss(torch.tensor([1.0, -1.0]), 0.9)
    assert loss.shape == (2,), "elementwise: no mean"
    assert torch.allclose(loss, torch.tensor([0.9, 0.1])), "u > 0 weighs tau = 0.9, u < 0 weighs 1 - tau = 0.1"


def test_part3a_expectile_one_half_is_half_the_squared_error(student):
    u = torch.randn(4, 3)
    assert torch.allclose(student.iql.expectile_loss(u, 0.5), 0.5 * u ** 2)


def test_part3b_value_loss_and_its_gradient_with_respect_to_v(student):
    v = torch.tensor([0.0, 0.0], requires_grad=True)
    target_q = torch.tensor([1.0, -1.0])
    loss = student.iql.iql_value_loss(v, target_q, 0.7)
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
    source_before = [p.clone() for p in source.parameters()]
    weight = target.weight
    student.iql.soft_update(target, source, 0.25)
    assert target.weight is weight, "update the target's parameters in place"
    for old, new, src in zip(before, target.parameters(), source.parameters()):
        assert torch.allclose(new, 0.75 * old + 0.25 * src), "theta' <- (1 - tau) theta' + tau theta"
    for old, src in zip(source_before, source.parameters()):
        assert torch.equal(old, src), "soft_update(target, source, tau) changes the target only, not the source"


# Part 3f
def _agent(student, **config):
    torch.manual_seed(0)
    return student.iql.IQL(4, 2, student.iql.IQLConfig(hidden=32, **config))


def test_part3f_update_changes_every_network_and_targets_slowly(student):
    agent = _agent(student)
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


# The tests below check one convention of HOMEWORK.md section 0 each, by comparing your update with your
# own update in a changed situation (other online critics, a V step that does nothing, tau = 0.5), or the
# batch of the given sampler with the data it comes from; never with the reference's numbers.
def _without_v_step(agent):
    """A copy of the agent whose V step changes nothing (V's optimizer steps with learning rate 0)."""
    copy_ = copy.deepcopy(agent)
    for group in copy_.value_optimizer.param_groups:
        group["lr"] = 0.0
    return copy_


def _other_online_critics(agent):
    """A copy of the agent with other online critics; its target critics are the same."""
    copy_ = copy.deepcopy(agent)
    with torch.no_grad():
        for p in copy_.q.parameters():
            p.add_(torch.randn_like(p))
    return copy_


def test_part3f_value_step_uses_the_target_critics(student):
    """Other online critics (the same target critics) must leave value_loss unchanged."""
    agent = _agent(student)
    other = _other_online_critics(agent)
    batch = random_batch()
    a, b = agent.update(batch), other.update(batch)
    assert abs(a["value_loss"] - b["value_loss"]) < 1e-6, \
        "HOMEWORK.md section 0, conventions: V regresses on min(Q1', Q2')(s, a) of the target critics, not the online" \
        " ones"


def test_part3f_advantage_uses_the_target_critics(student):
    """With a V step that changes nothing, other online critics must leave policy_loss unchanged."""
    agent = _without_v_step(_agent(student))
    other = _other_online_critics(agent)
    batch = random_batch()
    a, b = agent.update(batch), other.update(batch)
    assert abs(a["policy_loss"] - b["policy_loss"]) < 1e-6, \
        "HOMEWORK.md section 0, conventions: the advantage uses min(Q1', Q2')(s, a) of the target critics, not the" \
        " online ones"


def _moved_by_the_v_step(student, loss: str) -> bool:
    """Whether `loss` changes when the V step changes nothing (so the step that returns it uses the new V)."""
    agent = _agent(student, lr=1e-2)
    frozen = _without_v_step(agent)
    batch = random_batch()
    a, b = agent.update(batch), frozen.update(batch)
    return abs(a[loss] - b[loss]) > 1e-3 * abs(b[loss])


def test_part3f_policy_step_uses_the_new_v(student):
    """A V step that changes nothing must change policy_loss: the advantage uses V after the V step."""
    assert _moved_by_the_v_step(student, "policy_loss"), \
        "HOMEWORK.md section 0, conventions: the policy step uses the new V, after the V step"


def test_part3f_q_step_uses_the_new_v(student):
    """A V step that changes nothing must change q_loss: the TD target uses V(s') after the V step."""
    assert _moved_by_the_v_step(student, "q_loss"), \
        "HOMEWORK.md section 0, conventions: the Q step comes after the V step and uses the new V(s')"


def test_part3f_soft_update_of_both_target_critics_comes_last(student):
    """After one update (tau = 0.5), every target parameter is the mean of its old value and the updated
    online critics' parameter."""
    agent = _agent(student, tau=0.5)
    before = [p.clone() for p in agent.q_target.parameters()]
    agent.update(random_batch())
    for old, new, q in zip(before, agent.q_target.parameters(), agent.q.parameters()):
        assert torch.allclose(new, 0.5 * old + 0.5 * q, atol=1e-6), \
            "HOMEWORK.md section 0, conventions: after the Q step, soft-update both target critics toward the new Q"


def test_part3f_timeouts_are_not_terminals(student):
    """One update on a batch that IQL.sampler draws from data with timeouts and terminals; the batch's
    terminals must be the data's terminals at the transitions drawn, not their episode ends."""
    data = transitions([-1.0] * 8, ends=[1, 3, 5, 7], terminal_ends=[3, 7], obs_dim=4)
    agent = _agent(student, batch_size=64)
    batch = agent.sampler(data, 0).sample()
    agent.update(batch)
    terminal_of = {tuple(o): float(t) for o, t in zip(data.observations.tolist(), data.terminals)}
    expected = torch.tensor([terminal_of[tuple(o)] for o in batch.observations.tolist()])
    assert torch.equal(torch.as_tensor(batch.terminals, dtype=torch.float32), expected), \
        "HOMEWORK.md section 0, Data: timeouts are not terminals (batch.terminals must be the data's terminals, not" \
        " episode ends)"
