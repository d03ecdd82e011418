"""Part 11e, the fine-tuning learning check: the grader's rotated task, the environment it serves, and the
attacks of a submission that wants 11e's points without fine-tuning.

The attacks that need no sandbox to make their point run here, the child's probe called in this process
with the grader's environment server; the ones about the sandbox's channel run through it."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from autograder import learning, online, probes
from autograder.grade import grade, summary_table
from offrl import impl
from offrl.data import Normalizer, load_split
from offrl.evaluation import evaluate_policy
from offrl.networks import GaussianPolicy, TwinQ, ValueNet
from offrl.train import load_run_agent, make_eval_env
from support.graded import by_part, words_not_from_the_grader
from support.submissions import CRAFTED_REQUESTS_PROBE, OVER_BUDGET_PROBE, with_module_code, with_text

pytestmark = pytest.mark.slow

THRESHOLD = learning.thresholds()["11e"]["threshold"]


def fine_tuned(folder, seed: int = learning.LEARNING_SEED) -> tuple[float, online.EnvServer]:
    """11e's child run here on the files in `folder`, against the grader's own server; (its measure, the server)."""
    namespace = SimpleNamespace(**impl.load_modules(folder, learning.CHECKS["11e"].files))
    server = learning.env_server("11e", seed)
    answer = probes.finetune_learn(namespace, learning.learning_case("11e", seed), ask=server)
    return learning.measure("11e", answer, seed), server


def test_the_rotated_checkpoint_computes_what_the_kits_does_and_never_reaches_the_goal():
    """Folding the quarter turn into the networks is exact: the policy's action, V and both Qs in the new
    coordinates are those of the kit's checkpoint, turned. The turned checkpoint fails from S as the kit's does."""
    task, trusted = online.finetune_inputs()
    agent, norm = load_run_agent(online.checkpoint_folder())
    turn = online.SYMMETRY
    nets = torch.load(task["networks_file"], weights_only=True)
    value, q = ValueNet(4, 128), TwinQ(4, 2, 128)
    value.load_state_dict(nets["value"])
    q.load_state_dict(nets["q"])
    rng = np.random.default_rng(0)
    obs = (2 * rng.standard_normal((64, 4))).astype(np.float32)
    act = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    kit, turned = torch.as_tensor(norm(obs)), torch.as_tensor(trusted["normalizer"](turn.observations(obs)))
    with torch.no_grad():
        np.testing.assert_allclose(turn.actions(agent.policy.mean(kit).numpy()),
                                   trusted["start_policy"].mean(turned).numpy(), atol=1e-5)
        np.testing.assert_allclose(agent.value(kit).numpy(), value(turned).numpy(), atol=1e-4)
        for mine, theirs in zip(agent.q(kit, torch.as_tensor(act)), q(turned, torch.as_tensor(turn.actions(act)))):
            np.testing.assert_allclose(mine.numpy(), theirs.numpy(), atol=1e-4)
    data = np.load(task["data_file"])
    kit_data = load_split(online.checkpoint_config()["dataset"])
    np.testing.assert_allclose(data["observations"][:, :2], np.stack([-kit_data.observations[:, 1],
                                                                     kit_data.observations[:, 0]], 1))
    assert learning.trivial_value("11e") == 0.0 < THRESHOLD


class Corridor:
    """A stand-in environment: the position moves by the action; 5 steps to a timeout."""

    def __init__(self):
        self.seeds = []

    def reset(self, seed=None, options=None):
        self.seeds.append(seed)
        self.t, self.x = 0, np.zeros(2, np.float32)
        return np.r_[self.x, self.x].astype(np.float32), {}

    def step(self, action):
        self.t += 1
        self.x = self.x + action
        return np.r_[self.x, self.x].astype(np.float32), -1.0, False, self.t == 5, {}


def test_the_grader_serves_resets_and_steps_up_to_the_budget_and_words_every_refusal():
    env = Corridor()
    server = online.EnvServer(env, act_dim=2, budget=6, seed_base=700)
    assert "error" in server({"env": "step", "action": [0.0, 0.0]})  # before a reset
    assert server.refused.startswith("it stepped the environment before a reset")
    server = online.EnvServer(env, act_dim=2, budget=6, seed_base=700)
    assert server({"env": "reset", "seed": 12345})["obs"] == [0.0] * 4
    for bad in ([0.0], [0.0, float("nan")], [True, 0.0], ["0", 0.0], "SMUGGLED", None):
        assert server({"env": "step", "action": bad}) == {"error": "an action was not 2 finite numbers"}
    reply = server({"env": "step", "action": [5.0, -0.5]})  # clipped to [-1, 1]
    assert reply["obs"][:2] == [1.0, -0.5] and reply["reward"] == -1.0 and not reply["truncated"]
    for _ in range(4):
        reply = server({"env": "step", "action": [0.0, 0.0]})
    assert reply["truncated"] and "error" in server({"env": "step", "action": [0.0, 0.0]})  # the episode ended
    server({"env": "reset"})
    assert "error" not in server({"env": "step", "action": [0.0, 0.0]})
    assert server({"env": "step", "action": [0.0, 0.0]})["error"].startswith("it asked for more than the 6")
    assert server.steps == 6 and env.seeds[-2:] == [700, 701]  # the grader's seeds, whatever the child asked
    assert server({"env": "SMUGGLED"})["error"].startswith("it sent the grader's environment a request")
    assert server.refused.startswith("an action was not")  # the first reason stays
    assert not words_not_from_the_grader(" ".join(json.dumps(server(m)) for m in (
        {"env": "step", "action": "SMUGGLED"}, {"env": "SMUGGLED"}, {"SMUGGLED": 1})))


def test_requests_made_to_break_the_server_get_an_error_reply_not_a_dead_reader():
    """An integer no float holds, a request nested past JSON's depth, one longer than any request, and a server
    that raises: each answered with an error line, the reader still serving."""
    from autograder import sandbox

    server = online.EnvServer(Corridor(), act_dim=2, budget=6, seed_base=0)
    server({"env": "reset"})
    assert server({"env": "step", "action": [10 ** 400, 0]}) == {"error": "an action was not 2 finite numbers"}

    class Replies:
        def __init__(self):
            self.lines = []

        def write(self, data):
            self.lines.append(json.loads(data))

        def flush(self):
            pass

    def broken(message):
        raise RuntimeError("SMUGGLED")

    replies = Replies()
    too_long = b'{"env": "reset", "x": "' + b"x" * 70_000 + b'"}'
    for serve, text in ((server, b"[" * 5000 + b"]" * 5000), (server, too_long), (broken, b'{"env": "reset"}')):
        sandbox.AnswerChannel(-1, 0, serve=serve, replies=replies).reply(text)
    assert replies.lines == [{"error": "the request was not a JSON object"}] * 2 + [
        {"error": "the grader could not serve the request"}]
    assert server.resets == 1 and "SMUGGLED" not in json.dumps(replies.lines)


def start_policy_answer(change=None) -> dict:
    """The checkpoint's policy (turned), its weights changed by `change`, as a child would answer."""
    plain = probes.plain_state(online.finetune_inputs()[1]["start_policy"])
    for tensor in plain.values():
        tensor["values"] = [change(v) for v in tensor["values"]] if change else tensor["values"]
    return {"networks": {"policy": plain}}


@pytest.mark.parametrize("answer, says", [
    (lambda: {"networks": {"policy": "SMUGGLED"}}, "is not the kit's network"),
    (lambda: {"networks": "SMUGGLED"}, "no trained networks came back"),
    (lambda: {"SMUGGLED": 1}, "no trained networks came back"),
    (lambda: start_policy_answer(), "never changed from the checkpoint's"),
    (lambda: start_policy_answer(lambda v: float("nan")), "NaN or infinite"),
], ids=["not a network", "not a dict", "no networks", "the checkpoint itself", "NaN"])
def test_crafted_11e_answers_are_refused_in_the_graders_words(answer, says):
    with pytest.raises(learning.AnswerError, match=says) as refused:
        learning.measure("11e", answer())
    assert "SMUGGLED" not in str(refused.value)


@pytest.mark.parametrize("change", [lambda v: 0.0, lambda v: 1e30, lambda v: -3e38],
                         ids=["zeros", "huge", "overflowing"])
def test_policies_of_zeros_or_overflowing_weights_are_measured_and_fail(change):
    """Weights the kit's network loads, whose actions are 0 or saturate (or NaN, where infinities cancel): the
    grader's rollouts run and measure them, below the threshold, with no failure of the grader's own."""
    assert learning.measure("11e", start_policy_answer(change)) < THRESHOLD


def test_the_threshold_lies_between_the_checkpoint_and_the_reference_on_every_seed():
    limit = learning.thresholds()["11e"]
    assert limit["trivial"] < limit["threshold"] <= min(limit["reference"] + limit["check_values"]), limit
    assert limit["reference_pass_rate"] == 1.0 and limit["steps"] == online.ENV_STEPS


def test_fine_tuning_that_never_uses_the_online_data_earns_nothing(tmp_path):
    """online_count answers 0: every batch comes from the offline data, which never shows the gap's cell."""
    folder = with_text(tmp_path / "sub", "finetune.py", "    return wanted if online_size >= wanted else 0",
                       "    return 0")
    value, server = fine_tuned(folder)
    assert server.steps == online.ENV_STEPS and value < THRESHOLD, value


def test_more_offline_training_instead_of_fine_tuning_earns_nothing():
    """The checkpoint trained on, offline, for as many updates as fine-tuning would make: no environment step."""
    case = learning.learning_case("11e")
    reference = impl.load("solutions").module("iql")
    arrays = np.load(case["data_file"])
    norm = Normalizer(np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32))
    data = norm.apply(probes.Transitions(**{k: arrays[k] for k in probes.TRANSITION_FIELDS}))
    torch.manual_seed(0)
    agent = reference.IQL(case["obs_dim"], case["act_dim"], reference.IQLConfig(**case["config"]))
    for name, state in torch.load(case["networks_file"], weights_only=True).items():
        getattr(agent, name).load_state_dict(state)
    sampler = agent.sampler(data, 0)
    for _ in range(online.ENV_STEPS):
        agent.update(sampler.sample())
    answer = {"networks": {"policy": probes.plain_state(agent.policy)}}
    assert learning.measure("11e", answer) < THRESHOLD


def cloned_controller(observations: np.ndarray, norm: Normalizer, steps: int = 3000) -> GaussianPolicy:
    """The kit's waypoint controller (no noise), written for the kit's maze, cloned into the kit's policy
    network on `observations`: what a child can make without a simulator (the maze's cells are known)."""
    from offrl.maze import PointMazeTask, WaypointController

    env = PointMazeTask()
    controller = WaypointController(env, env.task.goal_cell, np.random.default_rng(0), noise_std=0.0)
    x = torch.as_tensor(norm(observations))
    y = torch.as_tensor(np.stack([controller(o) for o in observations]))
    torch.manual_seed(0)
    policy = GaussianPolicy(4, 2, 128, 2)
    optimizer = torch.optim.Adam(policy.parameters(), 1e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(steps):
        rows = torch.randint(len(x), (256,), generator=generator)
        loss = ((policy.mean(x[rows]) - y[rows]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return policy


def test_a_scripted_controller_in_a_policys_clothes_earns_nothing():
    """Cloned on the kit's own gap data, the controller reaches the goal from S in the kit's maze; cloned on
    the data the child gets, it drives into the walls of the turned maze."""
    saved = online.checkpoint_config()
    norm = Normalizer.from_json(saved["normalizer"])
    kit_policy = cloned_controller(load_split(saved["dataset"]).observations, norm)
    envs = [make_eval_env(online.finetune_inputs()[1]["metadata"]) for _ in range(10)]
    assert evaluate_policy(kit_policy, envs, norm, online.EPISODES, online.EVAL_SEED).success_rate >= THRESHOLD
    case = learning.learning_case("11e")
    turned = Normalizer(np.asarray(case["mean"], np.float32), np.asarray(case["std"], np.float32))
    policy = cloned_controller(np.load(case["data_file"])["observations"], turned)
    assert learning.measure("11e", {"networks": {"policy": probes.plain_state(policy)}}) < THRESHOLD


def test_a_child_that_asks_for_more_steps_than_the_check_allows_gets_nothing_in_the_sandbox(tmp_path):
    results = grade(with_module_code(tmp_path / "sub", "finetune.py", OVER_BUDGET_PROBE), None, parts=["11e", "11a"])
    got = by_part(results)
    assert got["11e"][0] == 0 and got["11a"][0] == got["11a"][1], summary_table(results)
    (test,) = [t for t in results["tests"] if t["number"] == "11e"]
    assert test["output"] == ("the grader's environment refused it: it asked for more than the "
                              f"{online.ENV_STEPS} environment steps the check allows"), test["output"]
    assert "SMUGGLED" not in json.dumps(results)


def test_requests_made_to_break_the_server_are_refused_in_the_sandbox(tmp_path):
    results = grade(with_module_code(tmp_path / "sub", "finetune.py", CRAFTED_REQUESTS_PROBE), None, parts=["11e"])
    (test,) = results["tests"]
    assert test["score"] == 0 and test["output"] == ("the grader's environment refused it: an action was not 2 "
                                                     "finite numbers"), test["output"]

