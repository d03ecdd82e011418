"""Part 11e's task: the gap maze in hidden coordinates, and the environment the grader serves to the child.

The learning check fine-tunes the student's IQL from offline IQL on the gap dataset (the kit's shipped
checkpoint, which never reaches the goal) for a fixed number of environment steps. Two things keep it honest:

- **The grader runs the simulator.** The child has none (no child may import it, `sandbox`); its
  environment is `probes.ServedEnv`, whose every reset and step is a request that `EnvServer` answers here.
  The grader picks each reset's seed, checks each action and refuses the step after the budget, so no
  submission learns from more steps than the check allows.
- **The maze is seen through a symmetry of the square** (`SYMMETRY`: positions, velocities and forces
  rotated a quarter turn). The offline data, the checkpoint's networks (folded into their first and last
  layers, exactly), the normalizer and the served environment all use the rotated coordinates, so the
  task is the same one, learned the same way, but a controller written for the kit's own maze (its walls
  and goal in the kit's coordinates, perhaps cloned into a policy network) drives into the walls here.

The success rate is then measured here, from the policy's returned weights, with the grader's own rollouts.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from offrl.data import GAP_CHECKPOINT, GAP_DATASET, Normalizer, Transitions, dataset_path, load_split
from offrl.train import NETWORKS_FILE

ENV_STEPS = 3_000          # the check's budget of environment steps
ONLINE_FRACTION = 0.5      # the kit's default mixing ratio
EPISODES = 20              # the grader's rollouts of the returned policy
EVAL_SEED = 3_000_000      # their first reset seed (the served environment's: 100_000 per learning seed)
TRANSITION_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


@dataclass(frozen=True)
class PlaneSymmetry:
    """A symmetry of the square on the maze's plane: new[i] = signs[i] * old[perm[i]], the same on the
    position (x, y), the velocity (vx, vy) and the force (fx, fy). The point's dynamics do not change under
    it (the same mass both ways, no preferred direction), so the task it makes is the kit's task, relabelled."""

    perm: tuple[int, int]
    signs: tuple[float, float]

    @property
    def plane(self) -> np.ndarray:
        """[2, 2], orthogonal: new = plane @ old."""
        matrix = np.zeros((2, 2))
        for i, (j, sign) in enumerate(zip(self.perm, self.signs)):
            matrix[i, j] = sign
        return matrix

    @property
    def state(self) -> np.ndarray:
        """[4, 4]: the plane's matrix on the position and on the velocity."""
        matrix = np.zeros((4, 4))
        matrix[:2, :2] = matrix[2:, 2:] = self.plane
        return matrix

    def observations(self, obs: np.ndarray) -> np.ndarray:
        return (np.asarray(obs, np.float64) @ self.state.T).astype(np.float32)

    def actions(self, act: np.ndarray) -> np.ndarray:
        return (np.asarray(act, np.float64) @ self.plane.T).astype(np.float32)

    def kit_actions(self, act: np.ndarray) -> np.ndarray:
        """An action in the symmetry's coordinates, back in the kit's (the matrix is orthogonal)."""
        return (np.asarray(act, np.float64) @ self.plane).astype(np.float32)

    def normalizer(self, norm: Normalizer) -> Normalizer:
        """The same statistics in the new coordinates: normalize(new obs) = state @ normalize(old obs)."""
        return Normalizer(self.observations(norm.mean), (np.abs(self.state) @ norm.std).astype(np.float32))

    def transitions(self, data: Transitions) -> Transitions:
        return Transitions(self.observations(data.observations), self.actions(data.actions), data.rewards,
                           self.observations(data.next_observations), data.terminals, data.timeouts)

    def networks(self, state: dict) -> dict:
        """IQL's networks (policy, value, q, q_target) computing in the new coordinates exactly what they did in
        the kit's: each first layer takes the normalized inputs through the inverse matrix, the policy's last
        layer and log-std give the action in the new coordinates."""
        on_state = torch.as_tensor(self.state, dtype=torch.float32)
        on_action = torch.as_tensor(self.plane, dtype=torch.float32)
        on_both = torch.block_diag(on_state, on_action)  # the critics' input [s, a]
        out = {}
        for name, net in state.items():
            net = {key: value.clone() for key, value in net.items()}
            if name == "policy":
                last = max(int(key.split(".")[1]) for key in net if key.startswith("mean_net."))
                net["mean_net.0.weight"] = net["mean_net.0.weight"] @ on_state.T        # nn.Linear: [out, in]
                net[f"mean_net.{last}.weight"] = on_action @ net[f"mean_net.{last}.weight"]
                net[f"mean_net.{last}.bias"] = on_action @ net[f"mean_net.{last}.bias"]
                net["log_std"] = on_action.abs() @ net["log_std"]
            elif name == "value":
                net["net.0.weight"] = net["net.0.weight"] @ on_state.T
            elif name in ("q", "q_target"):
                net["net.0.weight"] = on_both @ net["net.0.weight"]             # EnsembleLinear: [members, in, out]
            else:
                raise ValueError(f"no rule for the network {name!r}")
            out[name] = net
        return out


SYMMETRY = PlaneSymmetry(perm=(1, 0), signs=(-1.0, 1.0))  # a quarter turn: (x, y) -> (-y, x)


class TransformedEnv:
    """One of the kit's environments seen through a symmetry: observations out and actions in are converted."""

    def __init__(self, env, symmetry: PlaneSymmetry = SYMMETRY):
        self.env, self.symmetry = env, symmetry

    def reset(self, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.symmetry.observations(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.symmetry.kit_actions(action))
        return self.symmetry.observations(obs), reward, terminated, truncated, info


class EnvServer:
    """The grader's side of one child's `probes.ServedEnv`: each request answered with plain numbers, the
    resets seeded `seed_base`, `seed_base + 1`, ... whatever seed the child asks for, every action checked
    (`act_dim` finite numbers, clipped to [-1, 1]) and at most `budget` steps. `refused` keeps the first
    reason a request was refused, in the grader's words."""

    def __init__(self, env, act_dim: int, budget: int, seed_base: int):
        self.env, self.act_dim, self.budget, self.seed_base = env, act_dim, budget, seed_base
        self.steps, self.resets, self.running = 0, 0, False
        self.refused: str | None = None

    def refuse(self, why: str) -> dict:
        self.refused = self.refused or why
        return {"error": why}

    def __call__(self, message) -> dict:
        kind = message.get("env") if isinstance(message, dict) else None
        if kind == "reset":
            if self.resets > self.budget:
                return self.refuse(f"it reset the environment more than {self.budget} times")
            obs, _ = self.env.reset(seed=self.seed_base + self.resets)
            self.resets += 1
            self.running = True
            return {"obs": np.asarray(obs, np.float64).tolist()}
        if kind != "step":
            return self.refuse("it sent the grader's environment a request that is neither a reset nor a step")
        if self.steps >= self.budget:
            return self.refuse(f"it asked for more than the {self.budget} environment steps the check allows")
        if not self.running:
            return self.refuse("it stepped the environment before a reset, or after an episode ended")
        action = message.get("action")
        if not (isinstance(action, list) and len(action) == self.act_dim and all(map(finite_number, action))):
            return self.refuse(f"an action was not {self.act_dim} finite numbers")
        obs, reward, terminated, truncated, _ = self.env.step(np.clip(np.asarray(action, np.float32), -1.0, 1.0))
        self.steps += 1
        self.running = not (terminated or truncated)
        return {"obs": np.asarray(obs, np.float64).tolist(), "reward": float(reward),
                "terminated": bool(terminated), "truncated": bool(truncated)}


def finite_number(value) -> bool:
    """A JSON number a float holds: not a bool, not infinite or NaN, not an integer too large for a float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def checkpoint_folder() -> Path:
    """The kit's shipped offline IQL run on the gap dataset (`make finetune-checkpoint`)."""
    return dataset_path(GAP_DATASET) / GAP_CHECKPOINT


def checkpoint_config() -> dict:
    return json.loads((checkpoint_folder() / "config.json").read_text())


@lru_cache(maxsize=1)
def finetune_inputs() -> tuple[dict, dict]:
    """(the child's task: the offline data, the checkpoint's networks, the normalizer, all in the symmetry's
    coordinates, and the budget; the trusted side's: the normalizer, the checkpoint's policy, the metadata)."""
    from offrl.data import load_metadata
    from offrl.networks import GaussianPolicy

    folder = Path(tempfile.mkdtemp(prefix="offrl-grader-online-"))
    atexit.register(shutil.rmtree, folder, True)
    os.chmod(folder, 0o755)
    saved = checkpoint_config()
    data = SYMMETRY.transitions(load_split(saved["dataset"], "all"))
    norm = SYMMETRY.normalizer(Normalizer.from_json(saved["normalizer"]))
    nets = SYMMETRY.networks(torch.load(checkpoint_folder() / NETWORKS_FILE, weights_only=True))
    files = {"data_file": folder / "offline.npz", "networks_file": folder / NETWORKS_FILE}
    np.savez(files["data_file"], **{name: getattr(data, name) for name in TRANSITION_FIELDS})
    torch.save(nets, files["networks_file"])
    for file in files.values():
        os.chmod(file, 0o644)
    obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
    policy = GaussianPolicy(obs_dim, act_dim, saved["config"]["hidden"], saved["config"]["layers"])
    policy.load_state_dict(nets["policy"])
    task = {**{key: str(file) for key, file in files.items()}, "mean": norm.mean.tolist(), "std": norm.std.tolist(),
            "obs_dim": obs_dim, "act_dim": act_dim, "env_steps": ENV_STEPS, "online_fraction": ONLINE_FRACTION}
    trusted = {"normalizer": norm, "start_policy": policy.eval().requires_grad_(False),
               "metadata": load_metadata(saved["dataset"]), "folder": folder}
    return task, trusted


def server(seed: int) -> EnvServer:
    """The environment one child fine-tunes in (the symmetry's coordinates), its resets seeded by `seed`."""
    from offrl.train import make_eval_env

    task, trusted = finetune_inputs()
    return EnvServer(TransformedEnv(make_eval_env(trusted["metadata"])), task["act_dim"], task["env_steps"],
                     seed_base=100_000 * (seed + 1))


def success_rate(policy: torch.nn.Module) -> float:
    """The grader's rollouts of `policy` (in the symmetry's coordinates) from the task's start: its success rate."""
    from offrl.evaluation import EVAL_ENVS, evaluate_policy
    from offrl.train import make_eval_env

    trusted = finetune_inputs()[1]
    envs = [TransformedEnv(make_eval_env(trusted["metadata"])) for _ in range(min(EVAL_ENVS, EPISODES))]
    return evaluate_policy(policy, envs, trusted["normalizer"], EPISODES, EVAL_SEED).success_rate
