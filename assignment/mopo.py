"""Model-based offline RL (HOMEWORK.md section 13, optional): MOPO (Yu et al., 2020) and COMBO (Yu et al.,
2021), one agent with two configs.

Both let the policy practise in a learned model of the data, and both must distrust the model where it is
wrong. The model T_hat is the kit's ensemble of Gaussian MLPs (`offrl.dynamics`), fitted on the data's
training split when the run starts by the negative log-likelihood of `ensemble_nll`, its elites picked on the
validation split. Every `rollout_every`
updates, `rollout_starts` states of the data each take up to `horizon` imagined steps with the policy:

    s_0 ~ D,   a_t ~ pi(.|s_t),   (s_t+1, r_t) ~ T_hat_i(.|s_t, a_t)       i: an elite drawn per row and step

An imagined episode ends where the data says the task ends (`offrl.dynamics.NearestEnd`), and the imagined
transitions join a model buffer D_model that keeps the newest `model_retain` rollouts. Each update's batch
is a fraction `real_ratio` of D (its first rows) and the rest of D_model, on cql.py's actor-critic (twin Q,
entropy bonus beta, Polyak targets):

    y      = r + gamma (1 - terminal) min(Q1', Q2')(s', a'),   a' ~ pi(.|s')             (no gradient)
    L_Qi   = E_batch [ (Q_i(s, a) - y)^2 ] + alpha * penalty(Q_i)
    L_pi   = E_batch [ beta log pi(a~|s) - min(Q1, Q2)(s, a~) ],   a~ ~ pi(.|s), reparameterized

The two methods differ in how they distrust the model:

MOPO (alpha = 0): the reward of an imagined step is lowered by the ensemble's uncertainty there,
    r~ = r_hat - lambda u(s, a),   u(s, a) = max_i || sigma_i(s, a) ||_2 over the elites i

COMBO (lambda = 0): the model's reward as it is, and CQL's penalty (cql.py's `cql_penalty`) pushes Q down
on actions at the model's states and up at the data's (s, a):
    penalty = E_{s ~ D_model} [ log sum_k exp(Q(s, a_k) - log mu(a_k|s)) ] - E_{(s, a) ~ D} [ Q(s, a) ]
with mu cql.py's proposal (half uniform, half the policy). COMBO's batches are half real, half model
(real_ratio 0.5), so that cql_penalty of the real rows' Q and the model rows' sampled Q is that difference.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch

from offrl.data import Batch, BatchSampler, Transitions
from offrl.dynamics import EnsembleConfig, GaussianEnsemble, ModelTerms, NearestEnd, fit
from offrl.networks import GaussianPolicy, TwinQ, adam

try:  # COMBO alone needs cql.py (part 8's file): MOPO runs without it
    from cql import cql_penalty
except ModuleNotFoundError:
    cql_penalty = None


def ensemble_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The ensemble's Gaussian negative log-likelihood, without its constants (HOMEWORK.md section 13):

        L = mean_{i, b, d} [ (mu_i,bd - y_bd)^2 exp(-log sigma^2_i,bd) + log sigma^2_i,bd ]

    Args:
        mean, log_var: [M, B, D] every member's predicted mean and log-variance of y = [s' - s, r] (standardized);
        target: [B, D] the data's y (the same for every member) or [M, B, D] (a batch per member).
    Returns:
        A scalar tensor, with the gradient of mean and log_var.
    """
    # TODO (Part 13a, HOMEWORK.md section 13): the squared error weighted by the inverse variance exp(-log_var),
    # plus log_var, averaged over members, rows and outputs (no 1/2, no log 2 pi). A scalar tensor.
    # HINT: broadcasting takes a [B, D] target against [M, B, D] predictions; use torch.exp(-log_var), not a
    #   division by a variance, so that a very negative log_var stays finite.
    raise NotImplementedError("Part 13a (ensemble_nll) is not implemented yet: see HOMEWORK.md section 13.")


def uncertainty(log_var: torch.Tensor) -> torch.Tensor:
    """MOPO's uncertainty, what its penalty multiplies (HOMEWORK.md section 13):

        u(s, a) = max_i || sigma_i(s, a) ||_2,   sigma_i = exp(log_var_i / 2),   i over the elites

    Args:
        log_var: [E, B, D] the elites' predicted log-variances of y at (s, a).
    Returns:
        [B] u of each row.
    """
    # TODO (Part 13b, HOMEWORK.md section 13): each elite's standard deviations exp(log_var / 2), their L2 norm
    # over the D outputs ([E, B]), then the largest over the E elites. [B].
    # HINT: .norm(dim=-1) then .amax(dim=0).
    raise NotImplementedError("Part 13b (uncertainty) is not implemented yet: see HOMEWORK.md section 13.")


def imagine_step(model: GaussianEnsemble, policy: GaussianPolicy, obs: torch.Tensor, penalty: float,
                 ends: NearestEnd, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """One imagined step of every row (HOMEWORK.md section 13): a ~ pi(.|s), (s', r_hat) from the model,
    MOPO's penalized reward r~ = r_hat - lambda u(s, a), whether the episode ends at s'.

    Args:
        model: `model.step(obs, act, generator, ends) -> (s' [B, S], r_hat [B], terminal [B] bool,
            log_var [E, B, S + 1])`, one elite per row, drawn with `generator`.
        policy: `policy.act(obs, deterministic=False)` samples an action [B, A].
        obs: [B, S] normalized states; penalty: lambda; ends: the task's end rule, passed on to the model;
        generator: the rollout's random generator, passed on to the model.
    Returns:
        (rows [B, 2 S + A + 2]: each row [s, a, r~, s', terminal] with terminal as 0/1,
         the next states [B', S] of the rows whose episode goes on, in order).
    """
    # TODO (Part 13c, HOMEWORK.md section 13): sample the actions from the policy (not its mean), take one model
    # step with the generator and the end rule, lower the model's reward by lambda u (u: Part 13b), and lay each
    # transition out as one row [s, a, r~, s', terminal]; return those rows and s' of the rows not ended.
    # HINT: call model.step once; u comes from Part 13b; torch.cat([...], dim=1) needs r~ and the terminal as
    #   [B, 1] columns (float).
    raise NotImplementedError("Part 13c (imagine_step) is not implemented yet: see HOMEWORK.md section 13.")


@torch.no_grad()
def imagine(model: GaussianEnsemble, policy: GaussianPolicy, starts: torch.Tensor, horizon: int, penalty: float,
            ends: NearestEnd, generator: torch.Generator) -> torch.Tensor:
    """Up to `horizon` imagined steps (`imagine_step`) from each normalized start state [N, S], a row stopping
    once its episode ends. Returns the transitions as rows [s, a, r~, s', terminal], one per imagined step."""
    rows, obs = [], starts
    for _ in range(horizon):
        step, obs = imagine_step(model, policy, obs, penalty, ends, generator)
        rows.append(step)
        if len(obs) == 0:
            break
    return torch.cat(rows)


@dataclass
class MOPOConfig:
    gamma: float = 0.99
    penalty: float = 1.0        # lambda, MOPO's reward penalty per unit of u
    alpha: float = 0.0          # the weight of CQL's penalty (COMBO's beta); MOPO has none
    real_ratio: float = 0.05    # of each batch, from the data
    horizon: int = 5            # h, imagined steps per rollout
    rollout_every: int = 250    # updates between rollouts
    rollout_starts: int = 2500  # data states a rollout starts from
    model_retain: int = 20      # rollouts the model buffer keeps
    model_steps: int = 4000     # updates of the dynamics ensemble before the agent's first
    end_dims: int = 2           # the leading state coordinates the task's end depends on (the maze's x, y)
    end_reach: float = 0.3      # how near a data end an imagined s' must lie, in normalized units
    num_samples: int = 4        # K uniform and K policy actions per model state in COMBO's penalty
    entropy: float = 0.1        # beta, the actor's entropy bonus (as in cql.py)
    tau: float = 0.005
    hidden: int = 256
    layers: int = 2
    lr: float = 3e-4
    batch_size: int = 256


@dataclass
class COMBOConfig(MOPOConfig):
    penalty: float = 0.0
    alpha: float = 1.0
    real_ratio: float = 0.5


class ModelSampler:
    """Batches of the agent's `real_rows` data rows first, then model rows uniform from D_model; it fits the
    model when made and refills D_model every `rollout_every` batches, from the policy as it is then."""

    def __init__(self, agent: ModelBased, data: Transitions, seed: int):
        cfg, self.agent = agent.config, agent
        terms = ModelTerms(ensemble_nll, uncertainty)
        self.model = fit(data, terms, EnsembleConfig(steps=cfg.model_steps), seed, progress=False)[0]
        self.ends = NearestEnd(data, cfg.end_dims, cfg.end_reach)
        self.real = BatchSampler(data, agent.real_rows, seed, agent.device) if agent.real_rows else None
        self.starts = torch.as_tensor(data.observations)
        self.widths = [data.observations.shape[1], data.actions.shape[1], 1, data.observations.shape[1], 1]
        self.rows = torch.zeros(cfg.rollout_starts * cfg.horizon * cfg.model_retain, sum(self.widths))
        self.size, self.cursor, self.batches = 0, 0, 0
        self.generator = torch.Generator().manual_seed(seed)

    def rollout(self) -> None:
        cfg = self.agent.config
        picks = torch.randint(len(self.starts), (cfg.rollout_starts,), generator=self.generator)
        new = imagine(self.model, self.agent.policy, self.starts[picks], cfg.horizon, cfg.penalty, self.ends,
                      self.generator)
        where = (self.cursor + torch.arange(len(new))) % len(self.rows)  # the oldest rows give way
        self.rows[where] = new
        self.cursor = int(where[-1] + 1) % len(self.rows)
        self.size = min(len(self.rows), self.size + len(new))

    def sample(self) -> Batch:
        if self.batches % self.agent.config.rollout_every == 0:
            self.rollout()
        self.batches += 1
        picks = torch.randint(self.size, (self.agent.config.batch_size - self.agent.real_rows,),
                              generator=self.generator)
        obs, act, rew, next_obs, term = self.rows[picks].to(self.agent.device).split(self.widths, 1)
        model = Batch(obs, act, rew[:, 0], next_obs, term[:, 0])
        if self.real is None:
            return model
        real = self.real.sample()
        return Batch(*(torch.cat([getattr(real, name), getattr(model, name)]) for name in
                       ("observations", "actions", "rewards", "next_observations", "terminals")))


class ModelBased:
    """MOPO with MOPOConfig, COMBO with COMBOConfig: the module docstring's agent."""

    def __init__(self, obs_dim: int, act_dim: int, config: MOPOConfig, device: str | torch.device = "cpu"):
        self.config, self.device = config, torch.device(device)
        self.real_rows = round(config.real_ratio * config.batch_size)
        if not 0 <= self.real_rows < config.batch_size:
            raise ValueError(f"real_ratio must leave model rows in a batch: got {config.real_ratio}")
        if config.alpha > 0 and cql_penalty is None:
            raise ValueError("COMBO (alpha > 0) uses cql.py's cql_penalty, and there is no cql.py beside mopo.py")
        if config.alpha > 0 and 2 * self.real_rows != config.batch_size:
            raise ValueError("COMBO's penalty pairs each real row with a model row: real_ratio must be 0.5 "
                             f"when alpha > 0, got {config.real_ratio}")
        self.policy = GaussianPolicy(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q = TwinQ(obs_dim, act_dim, config.hidden, config.layers).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.policy_optimizer = adam(self.policy, config.lr)
        self.q_optimizer = adam(self.q, config.lr)

    def sampler(self, data: Transitions, seed: int) -> ModelSampler:
        return ModelSampler(self, data, seed)

    def update(self, batch: Batch) -> dict[str, float]:
        """One step of the critics (TD on the mixed batch, plus COMBO's penalty), the actor, the targets."""
        cfg, n = self.config, self.real_rows
        s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards, batch.next_observations,
                                 batch.terminals)
        A, K = a.shape[1], cfg.num_samples

        with torch.no_grad():
            next_act, _ = self.policy.sample(s_next)
            y = r + cfg.gamma * (1.0 - done) * torch.min(*self.q_target(s_next, next_act))
        q1, q2 = self.q(s, a)
        q_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        penalty = torch.zeros(())
        if cfg.alpha > 0:  # COMBO: down at the model rows' states, up at the real rows' (s, a)
            states = s[n:]
            M = states.shape[0]
            with torch.no_grad():
                repeated = states.repeat(K, 1)
                uniform = torch.rand(K * M, A, device=s.device) * 2 - 1
                policy_act, policy_log_prob = self.policy.sample(repeated)
                log_proposal = torch.cat([torch.full((K, M), -A * math.log(2.0), device=s.device),
                                          policy_log_prob.view(K, M)]).T
            q1_sampled, q2_sampled = self.q(torch.cat([repeated, repeated]), torch.cat([uniform, policy_act]))
            penalty = (cql_penalty(q1[:n], q1_sampled.view(2 * K, M).T, log_proposal)
                       + cql_penalty(q2[:n], q2_sampled.view(2 * K, M).T, log_proposal))
            q_loss = q_loss + cfg.alpha * penalty
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()

        new_act, log_prob = self.policy.sample(s)
        q_policy = torch.min(*self.q(s, new_act))
        policy_loss = (cfg.entropy * log_prob - q_policy).mean()
        self.policy_optimizer.zero_grad()
        policy_loss.backward()
        self.policy_optimizer.step()

        with torch.no_grad():
            for target_param, param in zip(self.q_target.parameters(), self.q.parameters()):
                target_param.lerp_(param, cfg.tau)
            q_data = torch.min(q1, q2)
        return {"q_loss": q_loss.item(), "combo_penalty": penalty.item(), "policy_loss": policy_loss.item(),
                "mean_q_real": q_data[:n].mean().item() if n else float("nan"),
                "mean_q_model": q_data[n:].mean().item(), "mean_model_reward": r[n:].mean().item()}
