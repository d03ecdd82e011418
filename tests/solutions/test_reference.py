"""The reference student files (solutions/): the public sanity tests run on them (imported from
assignment/tests, not repeated here), the cases those tests do not cover, and the public tests' own
promise: a convention of the handout broken in IQL.update fails the public test of that convention."""

import copy
import importlib.util
import inspect
import sys

import numpy as np
import pytest
import torch

from offrl import impl
from offrl.networks import GaussianPolicy
from support import ROOT, make_transitions, public_helpers, random_batch
from support.submissions import (
    IQL_VARIANTS,
    OFFLINE_ROWS_FIRST,
    OPTIONAL_ALTERNATIVES,
    with_blocks,
    with_iql_variant,
    with_text,
)


def _public_tests() -> dict:
    """Every test function of assignment/tests, loaded with that folder's conftest as their `conftest`."""
    saved = sys.modules.get("conftest")
    sys.modules["conftest"] = public_helpers()
    tests = {}
    try:
        for path in sorted((ROOT / "assignment" / "tests").glob("test_*.py")):
            spec = importlib.util.spec_from_file_location(f"public_{path.stem}", path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            tests.update({name: f for name, f in vars(module).items() if name.startswith("test_") and callable(f)})
    finally:
        if saved is None:
            sys.modules.pop("conftest")
        else:
            sys.modules["conftest"] = saved
    return tests


PUBLIC = _public_tests()


@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_public_test_passes_on_the_reference(reference, name):
    assert list(inspect.signature(PUBLIC[name]).parameters) == ["student"]
    PUBLIC[name](reference)


# A convention broken in IQL.update, and the public test that must fail on it (None: no public test checks it;
# the hidden tests do).
PUBLIC_TEST_OF = {
    "online critics for V's target and the advantage": "test_part3f_value_step_uses_the_target_critics",
    "online critics for V's target": "test_part3f_value_step_uses_the_target_critics",
    "online critics in the advantage": "test_part3f_advantage_uses_the_target_critics",
    "V from before the V step in the advantage": "test_part3f_policy_step_uses_the_new_v",
    "Q step before the V step": "test_part3f_q_step_uses_the_new_v",
    "soft update before the Q step": "test_part3f_soft_update_of_both_target_critics_comes_last",
    "CORL's averaged critic loss": None,
    "timeouts treated as terminals": "test_part3f_timeouts_are_not_terminals",
}
CONVENTION_WORDS = {
    "test_part3f_value_step_uses_the_target_critics": "V regresses on min(Q1', Q2')(s, a) of the target critics",
    "test_part3f_advantage_uses_the_target_critics": "the advantage uses min(Q1', Q2')(s, a) of the target critics",
    "test_part3f_policy_step_uses_the_new_v": "the policy step uses the new V",
    "test_part3f_q_step_uses_the_new_v": "the Q step comes after the V step and uses the new V(s')",
    "test_part3f_soft_update_of_both_target_critics_comes_last": "after the Q step, soft-update both target critics",
    "test_part3f_timeouts_are_not_terminals": "section 0, Data: timeouts are not terminals",
}


@pytest.mark.parametrize("name, body, edit, _", IQL_VARIANTS, ids=[v[0] for v in IQL_VARIANTS])
def test_a_broken_convention_fails_its_public_test_in_one_line(tmp_path, name, body, edit, _):
    assert set(PUBLIC_TEST_OF) == {v[0] for v in IQL_VARIANTS}
    student = impl.load(with_iql_variant(tmp_path / "sub", body, edit))
    failed = _failed_public_tests(student, "test_part3f")
    expected = PUBLIC_TEST_OF[name]
    if expected is None:
        assert failed == {}, failed
        return
    assert expected in failed, failed
    assert CONVENTION_WORDS[expected] in failed[expected] and "\n" not in failed[expected], failed[expected]


# The public tests of parts 12 and 13 (their names are long)
PART12A = "test_part12a_vae_loss_is_the_mean_squared_error_plus_half_the_mean_kl"
PART12B = "test_part12b_the_perturbation_is_bounded_by_phi_and_stays_in_the_box"
PART12C = "test_part12c_the_target_is_the_best_sample_of_the_soft_clipped_double_q"
PART13A = "test_part13a_the_ensembles_nll_weighs_each_error_by_its_inverse_variance"
PART13B = "test_part13b_u_is_the_largest_elites_norm_of_its_deviations"
PART13C = "test_part13c_one_imagined_step_lays_out_the_rows_and_keeps_the_rows_that_go_on"
# The natural slips of the optional parts' updates (a convention of the handout broken in the reference), the
# public test that must fail on each and the words its one-line message must hold.
OPTIONAL_SLIPS = [
    ("AWAC's target on the online critics", "awac.py", "y = awac_critic_target(self.q_target, self.policy",
     "y = awac_critic_target(self.q, self.policy", "test_part7c_critic_step_regresses_on_the_target_critics",
     "the critics' target y uses the target critics"),
    ("CQL's samples grouped .view(B, K)", "cql.py", ".view(2 * K, B).T", ".view(B, 2 * K)",
     "test_part8b_critic_step_penalizes_the_handouts_samples", ".view(K, B).T, not .view(B, K)"),
    ("the uniform proposal's log density with the wrong sign", "cql.py", "torch.full((K, B), -A * math.log(2.0)",
     "torch.full((K, B), A * math.log(2.0)", "test_part8b_critic_step_penalizes_the_handouts_samples",
     "log mu = -A log 2"),
    ("CQL's reported penalty the critics' mean", "cql.py", "penalty = (cql_penalty(q1",
     "penalty = 0.5 * (cql_penalty(q1", "test_part8b_critic_step_penalizes_the_handouts_samples",
     "the sum of the two critics' penalties"),
    ("CQL's target on the online critics", "cql.py", "torch.min(*self.q_target(s_next, next_act))",
     "torch.min(*self.q(s_next, next_act))", "test_part8b_critic_step_penalizes_the_handouts_samples",
     "the TD target y uses the target critics"),
    ("CQL's target action clamped", "cql.py", "next_act, _ = self.policy.sample(s_next)",
     "next_act = self.policy.act(s_next, deterministic=False)",
     "test_part8b_critic_step_penalizes_the_handouts_samples", "self.policy.sample(s'), unclamped"),
    ("FQE's target on the online network", "fqe.py", "y = fqe_target(self.q_target, self.policy",
     "y = fqe_target(self.q, self.policy",
     "test_part10b_fqe_update_fits_q_toward_the_target_and_moves_the_target_network",
     "the target y uses the target network"),
    ("online rows before the buffer holds its share", "finetune.py", "return wanted if online_size >= wanted else 0",
     "return min(wanted, online_size)", "test_part11a_online_count_switches_from_offline_to_mixed_batches",
     "the batch is all offline (0)"),
    ("the offline rows drawn first", "finetune.py", *OFFLINE_ROWS_FIRST,
     "test_part11b_mixed_batch_draws_the_online_rows_first_then_the_offline_ones", "the online indices first"),
    ("the mean action online", "finetune.py", "return policy.act(obs[None], deterministic=False)[0]",
     "return policy.act(obs[None])[0]", "test_part11c_exploration_action_samples_the_policy", "not its mean"),
    ("a timeout stored as a terminal", "finetune.py", "terminal = bool(terminated)",
     "terminal = bool(terminated or truncated)", "test_part11d_buffer_transition_normalizes_and_keeps_timeouts_apart",
     "is a timeout, not a terminal"),
    ("the KL summed over the latent", "bcq.py", "sigma.pow(2))).mean()", "sigma.pow(2))).sum(1).mean()",
     PART12A, "averaged over the latent dimensions"),
    ("the whole KL, not half", "bcq.py", "+ 0.5 * kl", "+ kl", PART12A, "half the KL"),
    ("log sigma for log sigma^2 in the KL", "bcq.py", "(1 + sigma.pow(2).log()", "(1 + sigma.log()",
     PART12A, "log sigma^2 in the KL"),
    ("the perturbation unbounded", "bcq.py", "phi * torch.tanh(raw)", "phi * raw",
     PART12B, "tanh bounds xi"),
    ("the perturbed action not clipped", "bcq.py", "return (act + phi * torch.tanh(raw)).clamp(-1.0, 1.0)",
     "return act + phi * torch.tanh(raw)", PART12B, "the clip keeps"),
    ("lambda on the max", "bcq.py", "lam * torch.min(next_q1, next_q2) + (1.0 - lam) * torch.max(next_q1, next_q2)",
     "lam * torch.max(next_q1, next_q2) + (1.0 - lam) * torch.min(next_q1, next_q2)",
     PART12C, "lambda weighs the min"),
    ("the samples averaged, not the best", "bcq.py", "mixed.max(dim=1).values", "mixed.mean(dim=1)",
     PART12C, "the best of the n samples"),
    ("the NLL without its log-variance", "mopo.py", "torch.exp(-log_var) + log_var).mean()",
     "torch.exp(-log_var)).mean()", PART13A, "the log-variance belongs in the loss"),
    ("half the NLL", "mopo.py", "return ((mean - target)", "return 0.5 * ((mean - target)",
     PART13A, "no factor 1/2"),
    ("the variances' norm for the deviations'", "mopo.py", "log_var.mul(0.5).exp().norm", "log_var.exp().norm",
     PART13B, "not of the variances"),
    ("the elites' mean uncertainty for the largest", "mopo.py", ".norm(dim=-1).amax(dim=0)",
     ".norm(dim=-1).mean(dim=0)", PART13B, "not the elites' mean"),
    ("the penalty added", "mopo.py", "reward - penalty * uncertainty(log_var)",
     "reward + penalty * uncertainty(log_var)", PART13C, "r~ = r - lambda u"),
    ("the mean action in the rollout", "mopo.py", "act = policy.act(obs, deterministic=False)\n    next_obs",
     "act = policy.act(obs)\n    next_obs", PART13C, "sampled from the policy"),
    ("the reward not penalized", "mopo.py", "reward - penalty * uncertainty(log_var)", "reward",
     PART13C, "the reward is penalized"),
    ("the model's own ends", "mopo.py", "model.step(obs, act, generator, ends)", "model.step(obs, act, generator)",
     PART13C, "the terminal of the end rule"),
]


def _failed_public_tests(student, prefix: str) -> dict[str, str]:
    failed = {}
    for test in (t for t in PUBLIC if t.startswith(prefix)):
        try:
            PUBLIC[test](student)
        except AssertionError as err:
            failed[test] = str(err)
    return failed


@pytest.mark.parametrize("name, file, old, new, test, words", OPTIONAL_SLIPS, ids=[s[0] for s in OPTIONAL_SLIPS])
def test_an_optional_parts_slip_fails_its_public_test_in_one_line(tmp_path, name, file, old, new, test, words):
    student = impl.load(with_text(tmp_path / "sub", file, old, new))
    failed = _failed_public_tests(student, test[:len("test_part10")])
    assert test in failed, failed
    assert failed[test].startswith("HOMEWORK.md section") and words in failed[test] and "\n" not in failed[test]


def test_correct_optional_code_written_otherwise_passes_every_public_test(tmp_path):
    student = impl.load(with_blocks(tmp_path / "alt", OPTIONAL_ALTERNATIVES))
    assert _failed_public_tests(student, "test_part") == {}


# ------------------------------------------------------- what the public tests leave out (no repeats)
def test_filter_top_trajectories_rounds_a_fraction_of_an_episode_up(reference):
    data = make_transitions([1, 2, 5, 2, 3, 1], ends=[1, 2, 4, 5])  # returns 3, 5, 5, 1
    assert reference.filtered_bc.filter_top_trajectories(data, 51).rewards.tolist() == [1, 2, 5, 2, 3]  # k = 3


def test_bc_loss_is_the_gaussian_negative_log_likelihood(reference):
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, hidden=16)
    obs, act = torch.randn(5, 3), torch.rand(5, 2) * 2 - 1
    dist = torch.distributions.Normal(policy.mean(obs), policy.std())
    expected = -dist.log_prob(act).sum(-1).mean()
    assert torch.allclose(reference.filtered_bc.bc_loss(policy, obs, act), expected, atol=1e-6)


def test_weighted_bc_with_unit_weights_is_bc(reference):
    torch.manual_seed(1)
    policy = GaussianPolicy(3, 2, hidden=16)
    obs, act = torch.randn(4, 3), torch.rand(4, 2) * 2 - 1
    loss = reference.awr.weighted_bc_loss(policy, obs, act, torch.ones(4))
    assert torch.allclose(loss, reference.filtered_bc.bc_loss(policy, obs, act))


def test_iql_q_target_takes_bool_terminals(reference):
    next_v = torch.tensor([10.0, 10.0], requires_grad=True)
    y = reference.iql.iql_q_target(torch.tensor([-1.0, 0.0]), torch.tensor([False, True]), next_v, 0.9)
    assert torch.allclose(y, torch.tensor([8.0, 0.0])) and not y.requires_grad


def test_iql_update_follows_the_official_order(reference):
    """Rebuild one update by hand from the same start, target critics unlike the online ones: V step on the
    target critics, actor with V_new and the target critics, Q with V_new(s'), then the soft update."""
    torch.manual_seed(0)
    cfg = reference.iql.IQLConfig(hidden=32, tau=0.1)
    agent = reference.iql.IQL(4, 2, cfg)
    with torch.no_grad():
        for p in agent.q_target.parameters():
            p.add_(torch.randn_like(p))
    manual = copy.deepcopy(agent)
    batch = random_batch()
    metrics = agent.update(batch)

    s, a, r, s2, d = batch.observations, batch.actions, batch.rewards, batch.next_observations, batch.terminals
    with torch.no_grad():
        target_q = torch.min(*manual.q_target(s, a))
    v_loss = (torch.abs(cfg.expectile - (target_q - manual.value(s) < 0).float())
              * (target_q - manual.value(s)) ** 2).mean()
    manual.value_optimizer.zero_grad()
    v_loss.backward()
    manual.value_optimizer.step()
    with torch.no_grad():
        w = torch.exp((target_q - manual.value(s)) / cfg.temperature).clamp(max=cfg.max_weight)
    pi_loss = -(w * manual.policy.log_prob(s, a)).mean()
    manual.policy_optimizer.zero_grad()
    pi_loss.backward()
    manual.policy_optimizer.step()
    with torch.no_grad():
        y = r + cfg.gamma * (1 - d) * manual.value(s2)
    q1, q2 = manual.q(s, a)
    q_loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    manual.q_optimizer.zero_grad()
    q_loss.backward()
    manual.q_optimizer.step()
    with torch.no_grad():
        for pt, p in zip(manual.q_target.parameters(), manual.q.parameters()):
            pt.mul_(1 - cfg.tau).add_(cfg.tau * p)

    assert metrics["value_loss"] == pytest.approx(v_loss.item(), rel=1e-5)
    assert metrics["policy_loss"] == pytest.approx(pi_loss.item(), rel=1e-5)
    assert metrics["q_loss"] == pytest.approx(q_loss.item(), rel=1e-5)
    for net in ("value", "policy", "q", "q_target"):
        for p, m in zip(getattr(agent, net).parameters(), getattr(manual, net).parameters()):
            assert torch.allclose(p, m, atol=1e-6), net


def test_iql_targets_move_slowly_and_losses_stay_finite(reference):
    torch.manual_seed(0)
    agent = reference.iql.IQL(4, 2, reference.iql.IQLConfig(hidden=32))
    start = [p.clone() for p in agent.q_target.parameters()]
    for k in range(20):
        metrics = agent.update(random_batch(seed=k))
    assert all(np.isfinite(v) for v in metrics.values())
    moved = sum((p - s).abs().sum().item() for p, s in zip(agent.q_target.parameters(), start))
    online = sum((p - s).abs().sum().item() for p, s in zip(agent.q.parameters(), start))
    assert 0 < moved < online


def test_awr_update_fits_value_toward_returns(reference):
    torch.manual_seed(0)
    agent = reference.awr.AWR(4, 2, reference.awr.AWRConfig(hidden=32, lr=1e-2))
    batch = random_batch()
    batch.returns = torch.full((32,), -5.0)
    first = agent.update(batch)["value_loss"]
    for _ in range(100):
        last = agent.update(batch)["value_loss"]
    assert last < 0.05 * first
