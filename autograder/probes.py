"""Probes: call one graded function on plain inputs and describe what came back as plain JSON.

The same probe runs twice per case: in the trusted grader with the reference files, and in the sandboxed
child with the student's files. The grader compares the two descriptions; it never receives an object
from the child. Inputs arrive as JSON (lists, numbers, seeds); networks are built from seeds, so both
sides start from identical weights. This file holds no expected values and no reference code.
Each probe is `probe(impl, case)`: `impl` holds the student files' modules (`impl.iql`, `impl.awr`, ...).
"""

from __future__ import annotations

import threading

import numpy as np
import torch

from offrl.data import Batch, Transitions
from offrl.impl import ALL_FILES

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def tensor(values, dtype="float32", requires_grad=False) -> torch.Tensor:
    return torch.tensor(values, dtype=DTYPES[dtype], requires_grad=requires_grad)


def describe(value) -> dict:
    """A tensor, array or number as {"shape", "dtype", "values", ...}; anything else as its type name."""
    if isinstance(value, torch.Tensor):
        detached = value.detach()
        return {"kind": "tensor", "shape": list(detached.shape), "dtype": str(detached.dtype).replace("torch.", ""),
                "values": detached.double().reshape(-1).tolist(), "requires_grad": bool(value.requires_grad)}
    if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
        return {"kind": "array", "shape": list(value.shape), "dtype": str(value.dtype),
                "values": value.astype(np.float64).reshape(-1).tolist()}
    if isinstance(value, (bool, int, float, np.floating, np.integer)) and not isinstance(value, np.bool_):
        return {"kind": "number", "shape": [], "values": [float(value)]}
    return {"kind": "other"}


def grad_of(grad: torch.Tensor | None) -> dict | None:
    return None if grad is None else describe(grad)


def param_grads(module: torch.nn.Module) -> list:
    return [None if param.grad is None else describe(param.grad) for param in module.parameters()]


def flat_params(module: torch.nn.Module) -> list[float]:
    return torch.cat([param.detach().double().reshape(-1) for param in module.parameters()]).tolist()


def transitions(case: dict) -> Transitions:
    n_steps = len(case["rewards"])
    ends = np.asarray(case["ends"], dtype=bool)
    terminals = np.asarray(case.get("terminals", [False] * n_steps), dtype=bool)
    return Transitions(observations=np.asarray(case["observations"], np.float32).reshape(n_steps, -1),
                       actions=np.asarray(case["actions"], np.float32).reshape(n_steps, -1),
                       rewards=np.asarray(case["rewards"], np.float32),
                       next_observations=np.asarray(case["observations"], np.float32).reshape(n_steps, -1) + 1.0,
                       terminals=terminals & ends, timeouts=ends & ~terminals)


def seeded(seed: int, build):
    torch.manual_seed(seed)
    return build()


# ----------------------------------------------------------------------------------------- part 1
def trajectory_returns(impl, case):
    rewards = np.asarray(case["rewards"], dtype=case["dtype"])
    return {"out": describe(impl.filtered_bc.trajectory_returns(rewards, np.asarray(case["ends"], bool)))}


def filter_top_trajectories(impl, case):
    kept = impl.filtered_bc.filter_top_trajectories(transitions(case), case["top_percent"])
    if not all(hasattr(kept, name) for name in ("observations", "actions", "rewards", "terminals", "timeouts")):
        return {"out": {"kind": "other"}}
    return {"out": describe(np.asarray(kept.rewards)), "observations": describe(np.asarray(kept.observations)),
            "actions": describe(np.asarray(kept.actions)),
            "ends": describe(np.asarray(kept.terminals) | np.asarray(kept.timeouts))}


def _policy(case):
    from offrl.networks import GaussianPolicy

    policy = seeded(case["seed"], lambda: GaussianPolicy(case["obs_dim"], case["act_dim"], hidden=16))
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor(case["log_std"]))
    return policy


def bc_loss(impl, case):
    policy = _policy(case)
    loss = impl.filtered_bc.bc_loss(policy, tensor(case["obs"]), tensor(case["act"]))
    loss.backward()
    return {"out": describe(loss), "grads": param_grads(policy)}


# ----------------------------------------------------------------------------------------- part 2
def discounted_returns_to_go(impl, case):
    out = impl.awr.discounted_returns_to_go(np.asarray(case["rewards"], dtype=case["dtype"]),
                                         np.asarray(case["ends"], bool), case["gamma"])
    return {"out": describe(out)}


def value_mse_loss(impl, case):
    from offrl.networks import ValueNet

    value = seeded(case["seed"], lambda: ValueNet(case["obs_dim"], hidden=16))
    loss = impl.awr.value_mse_loss(value, tensor(case["obs"]), tensor(case["returns"]))
    loss.backward()
    return {"out": describe(loss), "grads": param_grads(value)}


def awr_weights(impl, case):
    advantages = tensor(case["advantages"], case["dtype"], requires_grad=True)
    weights = impl.awr.awr_weights(advantages * 1.0, case["temperature"], case["max_weight"]) \
        if case["max_weight"] is not None else impl.awr.awr_weights(advantages * 1.0, case["temperature"])
    return {"out": describe(weights), "grad_through": gradient_through(weights, advantages)}


def gradient_through(out, leaf: torch.Tensor):
    """d sum(out * leaf) / d leaf: exactly `out`'s values when `out` carries no gradient, something else
    when it does. "No gradient" is thus judged by the grader from values, never from a flag."""
    if not isinstance(out, torch.Tensor) or out.shape != leaf.shape:
        return None
    (out * leaf).sum().backward()
    return grad_of(leaf.grad)


def weighted_bc_loss(impl, case):
    policy = _policy(case)
    loss = impl.awr.weighted_bc_loss(policy, tensor(case["obs"]), tensor(case["act"]), tensor(case["weights"]))
    loss.backward()
    return {"out": describe(loss), "grads": param_grads(policy)}


# ----------------------------------------------------------------------------------------- part 3
def expectile_loss(impl, case):
    diff = tensor(case["diff"], case["dtype"]).reshape(case["shape"])
    return {"out": describe(impl.iql.expectile_loss(diff, case["expectile"]))}


def iql_value_loss(impl, case):
    v = tensor(case["v"], requires_grad=True)
    loss = impl.iql.iql_value_loss(v * 1.0, tensor(case["target_q"]), case["expectile"])
    loss.backward()
    return {"out": describe(loss), "v_grad": grad_of(v.grad)}


def iql_q_target(impl, case):
    next_v = tensor(case["next_v"], requires_grad=True)
    terminals = torch.tensor(case["terminals"], dtype=torch.bool) if case["bool_terminals"] \
        else tensor(case["terminals"])
    y = impl.iql.iql_q_target(tensor(case["rewards"]), terminals, next_v * 1.0, case["gamma"])
    return {"out": describe(y), "grad_through": gradient_through(y, next_v)}


def iql_q_loss(impl, case):
    q1, q2 = tensor(case["q1"], requires_grad=True), tensor(case["q2"], requires_grad=True)
    loss = impl.iql.iql_q_loss(q1 * 1.0, q2 * 1.0, tensor(case["y"]))
    loss.backward()
    return {"out": describe(loss), "q1_grad": grad_of(q1.grad), "q2_grad": grad_of(q2.grad)}


def soft_update(impl, case):
    from offrl.networks import TwinQ

    target = seeded(case["seed"], lambda: TwinQ(3, 2, hidden=8))
    source = seeded(case["seed"] + 1, lambda: TwinQ(3, 2, hidden=8))
    held = list(target.parameters())  # read again after the call: only an in-place update changes these
    impl.iql.soft_update(target, source, case["tau"])
    return {"out": describe(torch.tensor(flat_params(target))),
            "held_params": describe(torch.cat([param.detach().double().reshape(-1) for param in held])),
            "source_params": describe(torch.tensor(flat_params(source)))}


def _batch(plain: dict) -> Batch:
    rows = len(plain["rewards"])
    return Batch(observations=tensor(plain["observations"]).reshape(rows, -1),
                 actions=tensor(plain["actions"]).reshape(rows, -1), rewards=tensor(plain["rewards"]),
                 next_observations=tensor(plain["next_observations"]).reshape(rows, -1),
                 terminals=tensor(plain["terminals"]))


IQL_NETWORKS = ("value", "policy", "q", "q_target")


def iql_update(impl, case, update=None, sampler=None):
    """IQL.update on the case's batches, or on batches that IQL.sampler draws from the case's dataset: the
    losses and the networks' parameters (every `stride`-th) after every update, and each batch drawn.

    Both sides start from the same networks: the agent built from the case's seed, its target critics
    replaced by critics built from `target_seed` where the case has one (unlike the online ones), and
    the optimizers named in `frozen` given a learning rate of 0 (that step made a no-op). `update(agent,
    batch)` and `sampler(agent, data, seed)` stand in for the agent's own methods where the grader computes
    its known wrong variants; the child always runs the submission's."""
    config = impl.iql.IQLConfig(**case["config"])
    agent = seeded(case["seed"], lambda: impl.iql.IQL(case["obs_dim"], case["act_dim"], config))
    if "target_seed" in case:
        start = initial_networks(case["target_seed"], case["obs_dim"], case["act_dim"], config.hidden, config.layers,
                                 ["q"])
        agent.q_target.load_state_dict(start["q"].state_dict())
    for name in case.get("frozen", []):
        for group in getattr(agent, f"{name}_optimizer").param_groups:
            group["lr"] = 0.0
    stride = case.get("stride", 1)

    def snapshot() -> dict:
        return {name: describe(torch.tensor(flat_params(getattr(agent, name))[::stride])) for name in IQL_NETWORKS}

    out = {"start": snapshot(), "tau": float(config.tau), "updates": []}
    if "dataset" in case:
        data = transitions(case["dataset"])
        draw = sampler(agent, data, case["sampler_seed"]) if sampler else agent.sampler(data, case["sampler_seed"])
        out["data"] = {"observations": describe(data.observations), "terminals": describe(data.terminals),
                       "timeouts": describe(data.timeouts)}
        batches = (draw.sample() for _ in range(case["steps"]))
    else:
        batches = (_batch(plain) for plain in case["batches"])
    for batch in batches:
        record = {"batch": {"observations": describe(batch.observations), "terminals": describe(batch.terminals)}} \
            if "dataset" in case else {}
        metrics = update(agent, batch) if update else agent.update(batch)
        record["metrics"] = {key: float(metrics[key]) for key in ("value_loss", "policy_loss", "q_loss")}
        out["updates"].append({**record, **snapshot()})
    return out


# ------------------------------------------------------------------------------- parts 7 and 8
class ScriptedPolicy:
    """A policy whose sampled actions are known on both sides, whatever order or batching the code that
    calls it uses: `act(obs, deterministic=False)` gives row i of `samples[state]` the i-th time a state is
    asked, the state found by its exact observation; the mean (`act(obs)`, `mean(obs)`) gives `means[state]`."""

    def __init__(self, obs, means, samples):
        self.keys = [tuple(row) for row in torch.as_tensor(obs, dtype=torch.float32).tolist()]
        self.means, self.samples = tensor(means), tensor(samples)  # [N, A], [N, K, A]
        self.asked = [0] * len(self.keys)

    def _rows(self, obs) -> list[int]:
        return [self.keys.index(tuple(row)) for row in obs.detach().float().tolist()]

    def mean(self, obs):
        return self.means[self._rows(obs)].to(obs.dtype)

    def act(self, obs, deterministic=True):
        rows = self._rows(obs)
        if deterministic:
            return self.means[rows].to(obs.dtype)
        picked = []
        for row in rows:
            picked.append(self.samples[row, self.asked[row] % self.samples.shape[1]])
            self.asked[row] += 1
        return torch.stack(picked).to(obs.dtype)

    def sample(self, obs):
        act = self.act(obs, deterministic=False)
        return act, torch.zeros(act.shape[0], dtype=obs.dtype)


def _scripted(case):
    return ScriptedPolicy(case["policy_obs"], case["means"], case["samples"])


def _twin_q(seed: int, obs_dim: int, act_dim: int):
    from offrl.networks import TwinQ

    return seeded(seed, lambda: TwinQ(obs_dim, act_dim, hidden=16))


def _grads_if_any(out, module: torch.nn.Module) -> list | None:
    """The module's parameter gradients of sum(out) when `out` carries a gradient, else None: "no gradient"
    judged from values (the reference's answer is None)."""
    if not isinstance(out, torch.Tensor) or not out.requires_grad:
        return None
    out.sum().backward()
    return param_grads(module)


def awac_critic_target(impl, case):
    q_target = _twin_q(case["seed"], case["obs_dim"], case["act_dim"])
    terminals = torch.tensor(case["terminals"], dtype=torch.bool) if case["bool_terminals"] \
        else tensor(case["terminals"])
    next_obs = tensor(case["policy_obs"])
    y = impl.awac.awac_critic_target(q_target, _scripted(case), tensor(case["rewards"]), terminals, next_obs,
                                  case["gamma"])
    return {"out": describe(y), "q_grads": _grads_if_any(y, q_target)}


def awac_advantages(impl, case):
    q = _twin_q(case["seed"], case["obs_dim"], case["act_dim"])
    obs = tensor(case["policy_obs"])
    adv = impl.awac.awac_advantages(q, _scripted(case), obs, tensor(case["act"]).reshape(obs.shape[0], -1),
                                 case["num_samples"])
    return {"out": describe(adv), "q_grads": _grads_if_any(adv, q)}


def state_noise(obs: torch.Tensor, act_dim: int) -> torch.Tensor:
    """A fixed pseudo-random function of the observation, [n, A]: the 'noise' of a sampled action in the update
    probes, so that which samples a state gets does not depend on the order of the code's calls."""
    weights = torch.arange(1, obs.shape[1] * act_dim + 1, dtype=obs.dtype).reshape(obs.shape[1], act_dim)
    return torch.sin(obs @ weights * 12.9898) * 1.7


def script_sampling(policy) -> None:
    """The agent's own Gaussian policy with its noise replaced by `state_noise`: `act(obs, False)` and
    `sample(obs)` (reparameterized, with its log-density) give the same sample for the same state."""
    policy.noise = lambda obs: state_noise(obs, policy.log_std.shape[0])


ACTOR_CRITIC_NETWORKS = ("policy", "q", "q_target")


def actor_critic_update(impl, case):
    """AWAC.update or CQL.update (`case["algo"]`) on the case's batches, the policy's sampling scripted
    (`script_sampling`) and torch's generator seeded before each update (CQL's uniform actions): the losses
    and the networks' parameters after every update."""
    module = getattr(impl, case["algo"])
    name = {"awac": "AWAC", "cql": "CQL"}[case["algo"]]
    config = getattr(module, f"{name}Config")(**case["config"])
    agent = seeded(case["seed"], lambda: getattr(module, name)(case["obs_dim"], case["act_dim"], config))
    if "target_seed" in case:  # target critics unlike the online ones: a mix-up of the two shows at once
        start = initial_networks(case["target_seed"], case["obs_dim"], case["act_dim"], config.hidden, config.layers,
                                 ["q"])
        agent.q_target.load_state_dict(start["q"].state_dict())
    script_sampling(agent.policy)

    def snapshot() -> dict:
        return {net: describe(torch.tensor(flat_params(getattr(agent, net)))) for net in ACTOR_CRITIC_NETWORKS}

    out = {"start": snapshot(), "updates": []}
    for index, plain in enumerate(case["batches"]):
        torch.manual_seed(case["seed"] + index)
        metrics = agent.update(_batch(plain))
        out["updates"].append({"metrics": {key: float(metrics[key]) for key in case["metrics"]}, **snapshot()})
    return out


def cql_penalty(impl, case):
    q_data = tensor(case["q_data"], requires_grad=True)
    q_sampled = tensor(case["q_sampled"], requires_grad=True)
    out = impl.cql.cql_penalty(q_data * 1.0, q_sampled * 1.0, tensor(case["log_proposal"]))
    if isinstance(out, torch.Tensor) and out.requires_grad:
        out.backward()
    return {"out": describe(out), "q_data_grad": grad_of(q_data.grad), "q_sampled_grad": grad_of(q_sampled.grad)}


# ----------------------------------------------------------------------------------------- part 9
def condition_on_return(impl, case):
    obs = tensor(case["obs"], case["dtype"])
    return {"out": describe(impl.rcbc.condition_on_return(obs, tensor(case["returns"], case["dtype"]), case["scale"]))}


def rcbc_loss(impl, case):
    policy = _policy({**case, "obs_dim": case["obs_dim"] + 1})
    loss = impl.rcbc.rcbc_loss(policy, tensor(case["obs"]), tensor(case["returns"]), tensor(case["act"]), case["scale"])
    loss.backward()
    return {"out": describe(loss), "grads": param_grads(policy)}


# ---------------------------------------------------------------------------------------- part 10
def _q_net(seed: int, obs_dim: int, act_dim: int, hidden: int = 16):
    from offrl.networks import QNet

    return seeded(seed, lambda: QNet(obs_dim, act_dim, hidden))


def fqe_target(impl, case):
    q_target = _q_net(case["seed"], case["obs_dim"], case["act_dim"])
    terminals = torch.tensor(case["terminals"], dtype=torch.bool) if case["bool_terminals"] \
        else tensor(case["terminals"])
    y = impl.fqe.fqe_target(q_target, _scripted(case), tensor(case["rewards"]), terminals, tensor(case["policy_obs"]),
                         case["gamma"])
    return {"out": describe(y), "q_grads": _grads_if_any(y, q_target)}


def fqe_estimate(impl, case):
    q = _q_net(case["seed"], case["obs_dim"], case["act_dim"])
    return {"out": describe(impl.fqe.fqe_estimate(q, _scripted(case), tensor(case["policy_obs"])))}


FQE_NETWORKS = ("q", "q_target")


def fqe_update(impl, case):
    """FQE.update on the case's batches for a fixed Gaussian policy built from the case's policy seed: the
    loss and both networks' parameters after every update."""
    from offrl.networks import GaussianPolicy

    config = impl.fqe.FQEConfig(**case["config"])
    policy = seeded(case["policy_seed"], lambda: GaussianPolicy(case["obs_dim"], case["act_dim"], hidden=16))
    agent = seeded(case["seed"], lambda: impl.fqe.FQE(case["obs_dim"], case["act_dim"], policy, config))
    if "target_seed" in case:  # a target network unlike the online one: a mix-up of the two shows at once
        start = _q_net(case["target_seed"], case["obs_dim"], case["act_dim"], config.hidden)
        agent.q_target.load_state_dict(start.state_dict())

    def snapshot() -> dict:
        return {net: describe(torch.tensor(flat_params(getattr(agent, net)))) for net in FQE_NETWORKS}

    out = {"start": snapshot(), "updates": []}
    for plain in case["batches"]:
        metrics = agent.update(_batch(plain))
        out["updates"].append({"metrics": {key: float(metrics[key]) for key in case["metrics"]}, **snapshot()})
    return out


# ---------------------------------------------------------------------------------- parts 12 and 13
def _leaf_grads(out, leaves: dict) -> dict | None:
    """Each leaf's gradient of sum(out) when `out` carries a gradient, else None ("no gradient" judged from
    values: the reference's answer is None where it should have none)."""
    if not isinstance(out, torch.Tensor) or not out.requires_grad:
        return None
    out.sum().backward()
    return {name: grad_of(leaf.grad) for name, leaf in leaves.items()}


def vae_loss(impl, case):
    leaves = {name: tensor(case[name], requires_grad=True) for name in ("reconstruction", "act", "mu", "sigma")}
    loss = impl.bcq.vae_loss(*(leaves[name] * 1.0 for name in ("reconstruction", "act", "mu", "sigma")))
    graded = {name: leaves[name] for name in ("reconstruction", "mu", "sigma")}
    return {"out": describe(loss), "grads": _leaf_grads(loss, graded)}


def perturbed_action(impl, case):
    act, raw = tensor(case["act"], requires_grad=True), tensor(case["raw"], requires_grad=True)
    out = impl.bcq.perturbed_action(act * 1.0, raw * 1.0, case["phi"])
    weighted = out * tensor(case["weights"]) if isinstance(out, torch.Tensor) and out.shape == raw.shape else None
    return {"out": describe(out), "grads": _leaf_grads(weighted, {"raw": raw, "act": act})}


def bcq_target(impl, case):
    next_q1, next_q2 = tensor(case["next_q1"], requires_grad=True), tensor(case["next_q2"], requires_grad=True)
    terminals = torch.tensor(case["terminals"], dtype=torch.bool) if case["bool_terminals"] \
        else tensor(case["terminals"])
    y = impl.bcq.bcq_target(tensor(case["rewards"]), terminals, next_q1 * 1.0, next_q2 * 1.0, case["gamma"],
                            case["lam"])
    return {"out": describe(y), "q_grads": _leaf_grads(y, {"next_q1": next_q1, "next_q2": next_q2})}


def ensemble_nll(impl, case):
    mean, log_var = tensor(case["mean"], requires_grad=True), tensor(case["log_var"], requires_grad=True)
    loss = impl.mopo.ensemble_nll(mean * 1.0, log_var * 1.0, tensor(case["target"]))
    return {"out": describe(loss), "grads": _leaf_grads(loss, {"mean": mean, "log_var": log_var})}


def uncertainty(impl, case):
    return {"out": describe(impl.mopo.uncertainty(tensor(case["log_var"])))}


def _ensemble(impl, case):
    """A small dynamics ensemble from the case's seed, its output statistics, elites and rewards the case's."""
    from offrl.dynamics import EnsembleConfig, GaussianEnsemble, ModelTerms

    config = EnsembleConfig(members=case["members"], elites=len(case["elites"]), hidden=16, layers=2)
    terms = ModelTerms(impl.mopo.ensemble_nll, impl.mopo.uncertainty)  # unused by a step: it takes no loss and no u
    model = seeded(case["seed"], lambda: GaussianEnsemble(case["obs_dim"], case["act_dim"], config, terms))
    with torch.no_grad():
        model.y_mean.copy_(tensor(case["y_mean"]))
        model.y_std.copy_(tensor(case["y_std"]))
        model.elites.copy_(torch.tensor(case["elites"]))
    return model.eval()


def imagine_step(impl, case):
    """One imagined step of the case's states through a seeded ensemble, with a scripted policy and an end rule
    of the case's (the first coordinate of s' above a threshold)."""
    threshold = case["end_above"]
    rows, next_obs = impl.mopo.imagine_step(_ensemble(impl, case), _scripted(case), tensor(case["policy_obs"]),
                                         case["penalty"], lambda s_next: s_next[:, 0] > threshold,
                                         torch.Generator().manual_seed(case["generator_seed"]))
    return {"out": describe(rows), "next": describe(next_obs)}


# ----------------------------------------------------------------------------------------- part 4
_GLOBAL_RNG = threading.Lock()
TRANSITION_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def initial_networks(seed: int, obs_dim: int, act_dim: int, hidden: int, layers: int, names) -> dict:
    """The kit's networks a learning check starts from, built from one seed by the child and the grader
    ("fqe_q": fitted Q evaluation's single QNet, asked for alone)."""
    from offrl.networks import GaussianPolicy, QNet, TwinQ, ValueNet

    build = {"policy": lambda: GaussianPolicy(obs_dim, act_dim, hidden, layers),
             "value": lambda: ValueNet(obs_dim, hidden, layers), "q": lambda: TwinQ(obs_dim, act_dim, hidden, layers),
             "fqe_q": lambda: QNet(obs_dim, act_dim, hidden, layers)}
    with _GLOBAL_RNG:  # the grader measures parts in threads: seeding and drawing must not interleave
        torch.manual_seed(seed)
        return {name: build[name]() for name in build if name in names}


def plain_state(module: torch.nn.Module) -> dict:
    return {key: {"shape": list(value.shape), "values": value.detach().double().reshape(-1).tolist()}
            for key, value in module.state_dict().items()}


def learn(impl, case):
    """Train the student's class from the shared initial networks; answer with the trained parameters."""
    from offrl.data import Normalizer

    arrays = np.load(case["data_file"], allow_pickle=False)
    data = Transitions(**{name: arrays[name] for name in TRANSITION_FIELDS})
    norm = Normalizer(np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32))
    module = getattr(impl, case["file"])
    config = getattr(module, case["config_class"])(**case["config"])
    if case["file"] == "fqe":
        return {"networks": {"q": [_fit_fqe(module, config, case, norm.apply(data), path)
                                   for path in case["policies"]]}}
    torch.manual_seed(case["seed"])
    agent = getattr(module, case["class"])(case["obs_dim"], case["act_dim"], config)
    start = initial_networks(case["seed"], case["obs_dim"], case["act_dim"], config.hidden, config.layers,
                             case["networks"])
    for name, net in start.items():
        getattr(agent, name).load_state_dict(net.state_dict())
    if "q" in start:
        agent.q_target.load_state_dict(start["q"].state_dict())
    sampler = agent.sampler(norm.apply(data), case["seed"])
    for _ in range(case["steps"]):
        agent.update(sampler.sample())
    return {"networks": {name: plain_state(getattr(agent, name)) for name in case["networks"]}}


def _fit_fqe(module, config, case: dict, data: Transitions, policy_file: str) -> dict:
    """The student's FQE of one policy (the kit's network, the grader's weights) from the shared start."""
    from offrl.networks import GaussianPolicy

    policy = GaussianPolicy(case["obs_dim"], case["act_dim"], *case["policy_size"])
    policy.load_state_dict(torch.load(policy_file, weights_only=True))
    torch.manual_seed(case["seed"])
    agent = module.FQE(case["obs_dim"], case["act_dim"], policy, config)
    start = initial_networks(case["seed"], case["obs_dim"], case["act_dim"], config.hidden, config.layers,
                             ["fqe_q"])["fqe_q"]
    agent.q.load_state_dict(start.state_dict())
    agent.q_target.load_state_dict(start.state_dict())
    sampler = agent.sampler(data, case["seed"])
    for _ in range(case["steps"]):
        agent.update(sampler.sample())
    return plain_state(agent.q)


# ---------------------------------------------------------------------------------------- part 11
def online_count(impl, case):
    return {"out": describe(impl.finetune.online_count(case["size"], case["batch"], case["fraction"],
                                                    case["has_offline"]))}


def _rows(case, key):
    return None if case.get(key) is None else tensor(case[key])


def mixed_batch(impl, case):
    generator = torch.Generator().manual_seed(case["seed"])
    rows = impl.finetune.mixed_batch(_rows(case, "offline"), _rows(case, "online"), case["batch"], case["n_online"],
                                  generator)
    return {"out": describe(rows)}


def exploration_action(impl, case):
    policy = _policy(case)
    torch.manual_seed(case["sample_seed"])
    return {"out": describe(impl.finetune.exploration_action(policy, tensor(case["obs"])))}


def buffer_transition(impl, case):
    from offrl.data import Normalizer

    normalizer = Normalizer(np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32))
    out = impl.finetune.buffer_transition(normalizer, np.asarray(case["obs"], np.float32),
                                       np.asarray(case["action"], np.float32), case["reward"],
                                       np.asarray(case["next_obs"], np.float32), case["terminated"], case["truncated"])
    if not isinstance(out, tuple) or len(out) != 6:
        return {"out": {"kind": "other"}}
    plain = [bool(item) if isinstance(item, (bool, np.bool_)) else item for item in out]
    return {"out": describe(np.asarray(plain[0])), "action": describe(np.asarray(plain[1])),
            "reward": describe(plain[2]), "next": describe(np.asarray(plain[3])),
            "flags": describe(np.asarray(plain[4:6], np.float64)) if all(isinstance(flag, bool) for flag in plain[4:6])
            else {"kind": "other"}}


# The grader's end of a served child's link (child.py sets it): (the answer channel, the standard input).
GRADER_LINK = None


def ask_grader(message: dict) -> dict:
    """One request to the grader over GRADER_LINK and its reply (sandbox.run_child's `serve`)."""
    import json

    if GRADER_LINK is None:
        raise RuntimeError("this child is not served by the grader")
    channel, replies = GRADER_LINK
    channel.write("ENV " + json.dumps(message) + "\n")
    channel.flush()
    reply = json.loads(replies.readline() or "null")
    if not isinstance(reply, dict) or "error" in reply:
        raise RuntimeError("the grader's environment refused the request")
    return reply


class ServedEnv:
    """The environment of part 11e as the child steps it: every reset and step is a request to the grader,
    which runs the simulator, picks the reset's seed and counts the steps (`autograder.online.EnvServer`)."""

    def __init__(self, ask=ask_grader):
        self.ask = ask

    def reset(self, seed=None, options=None):
        return np.asarray(self.ask({"env": "reset"})["obs"], np.float32), {}

    def step(self, action):
        reply = self.ask({"env": "step", "action": np.asarray(action, np.float64).reshape(-1).tolist()})
        return (np.asarray(reply["obs"], np.float32), float(reply["reward"]), bool(reply["terminated"]),
                bool(reply["truncated"]), {"success": bool(reply["terminated"])})


def finetune_learn(impl, case, ask=ask_grader):
    """Part 11e: the student's IQL from the grader's checkpoint, fine-tuned with the student's part 11 pieces
    for `env_steps` steps of the grader's environment (the kit's loop, `offrl.finetune.online_phase`);
    answer with the policy's parameters."""
    from offrl.data import Normalizer
    from offrl.finetune import OnlineRun, OnlineSettings, ReplayBuffer, online_phase

    arrays = np.load(case["data_file"], allow_pickle=False)
    norm = Normalizer(np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32))
    offline = norm.apply(Transitions(**{name: arrays[name] for name in TRANSITION_FIELDS}))
    torch.manual_seed(case["seed"])
    agent = impl.iql.IQL(case["obs_dim"], case["act_dim"], impl.iql.IQLConfig(**case["config"]))
    for name, state in torch.load(case["networks_file"], weights_only=True).items():
        getattr(agent, name).load_state_dict(state)
    settings = OnlineSettings(env_steps=case["env_steps"], online_fraction=case["online_fraction"])
    run = OnlineRun(ReplayBuffer(settings.env_steps, case["obs_dim"], case["act_dim"]))
    online_phase(agent, impl.finetune, norm, offline, [ServedEnv(ask)], settings, case["seed"], "cpu", False, run)
    return {"networks": {"policy": plain_state(agent.policy)}}


PROBES = {probe.__name__: probe for probe in (
    trajectory_returns, filter_top_trajectories, bc_loss, discounted_returns_to_go, value_mse_loss, awr_weights,
    weighted_bc_loss, expectile_loss, iql_value_loss, iql_q_target, iql_q_loss, soft_update, iql_update,
    awac_critic_target, awac_advantages, actor_critic_update, cql_penalty, condition_on_return, rcbc_loss, fqe_target,
    fqe_estimate, fqe_update, vae_loss, perturbed_action, bcq_target, ensemble_nll, uncertainty, imagine_step,
    online_count, mixed_batch, exploration_action, buffer_transition, learn, finetune_learn)}


def run(impl, probe: str, cases: list[dict]) -> list[dict]:
    """Each case separately: an exception in one case is reported for that case, the rest still run."""
    results = []
    for case in cases:
        try:
            results.append({"ok": True, **PROBES[probe](impl, case)})
        except NotImplementedError:
            results.append({"ok": False, "error": "NotImplementedError", "not_implemented": True})
        except Exception as err:  # noqa: BLE001 - the student's exception is data here
            results.append({"ok": False, "error": describe_exception(err)})
    return results


def describe_exception(err: BaseException) -> dict:
    """An exception as plain data: its type's name and the student file and line it was raised at. No
    message: the grader words the feedback itself, so nothing the student's code wrote can reach it."""
    import traceback

    out = {"type": type(err).__name__[:40]}
    for frame in reversed(traceback.extract_tb(err.__traceback__)):
        name = frame.filename.rsplit("/", 1)[-1]
        if name in ALL_FILES:
            out.update(file=name, line=frame.lineno)
            break
    return out
