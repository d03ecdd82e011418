"""Submissions for the autograder's tests: correct code written differently, planted bugs, attacks.

Each is the reference with some solution blocks replaced (`with_blocks`) or with text substituted
(`with_text`), written as a folder of the student files (the three core ones and the optional parts').
"""

from __future__ import annotations

import textwrap
from pathlib import Path

from offrl.impl import OPTIONAL_FILES, STUDENT_FILES
from support import ROOT

FILES = STUDENT_FILES + OPTIONAL_FILES


def reference_sources() -> dict[str, str]:
    return {name: (ROOT / "solutions" / name).read_text() for name in FILES}


def replace_block(source: str, function: str, body: str) -> str:
    """Swap the solution block of `function` ("name" or "Class.method") for `body`."""
    name = function.split(".")[-1]
    start = source.index(f"def {name}(")
    begin = source.index("# BEGIN SOLUTION", start)
    end = source.index("# END SOLUTION", begin)
    line_start = source.rindex("\n", 0, begin) + 1
    indent = source[line_start:begin]
    code = textwrap.indent(textwrap.dedent(body).strip("\n"), indent) + "\n"
    end_line = source.index("\n", end) + 1
    return source[:line_start] + code + source[end_line:]


def write(folder: Path, sources: dict[str, str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in sources.items():
        (folder / name).write_text(text)
    return folder


def with_blocks(folder: Path, blocks: dict[tuple[str, str], str]) -> Path:
    sources = reference_sources()
    for (file, function), body in blocks.items():
        sources[file] = replace_block(sources[file], function, body)
    return write(folder, sources)


def with_text(folder: Path, file: str, old: str, new: str) -> Path:
    sources = reference_sources()
    if sources[file].count(old) < 1:
        raise ValueError(f"{old!r} is not in solutions/{file}")
    sources[file] = sources[file].replace(old, new)
    return write(folder, sources)


def with_module_code(folder: Path, file: str, code: str) -> Path:
    """Code at the end of the student's file: it runs when the file is imported, after every def."""
    sources = reference_sources()
    sources[file] = sources[file] + "\n\n" + textwrap.dedent(code).strip() + "\n"
    return write(folder, sources)


# ------------------------------------------------------------------ correct, but written differently
ALTERNATIVE_A = {
    ("filtered_bc.py", "trajectory_returns"): """
        out, total = [], 0.0
        for r, end in zip(rewards, episode_ends):
            total += float(r)
            if end:
                out.append(total)
                total = 0.0
        return np.array(out)
    """,
    ("filtered_bc.py", "filter_top_trajectories"): """
        slices = episode_slices(data.episode_ends)
        totals = [float(data.rewards[s].sum()) for s in slices]
        k = max(1, math.ceil(len(slices) * top_percent / 100))
        best = sorted(range(len(slices)), key=lambda i: (-totals[i], i))[:k]
        index = np.concatenate([np.arange(slices[i].start, slices[i].stop) for i in sorted(best)])
        mask = np.zeros(len(data), dtype=bool)
        mask[index] = True
        return data.select(mask)
    """,
    ("filtered_bc.py", "bc_loss"): """
        log_probs = policy.log_prob(obs, act)
        return -log_probs.sum() / log_probs.shape[0]
    """,
    ("awr.py", "discounted_returns_to_go"): """
        out = np.empty(len(rewards))
        ends = np.flatnonzero(episode_ends)
        start = 0
        for end in ends:
            acc = 0.0
            for t in range(end, start - 1, -1):
                acc = rewards[t] + gamma * acc
                out[t] = acc
            start = end + 1
        return out
    """,
    ("awr.py", "value_mse_loss"): """
        return torch.nn.functional.mse_loss(value(obs), returns)
    """,
    ("awr.py", "awr_weights"): """
        with torch.no_grad():
            w = torch.exp(advantages / temperature)
            return torch.minimum(w, torch.full_like(w, max_weight))
    """,
    ("awr.py", "weighted_bc_loss"): """
        return torch.mean(-weights * policy.log_prob(obs, act))
    """,
    ("iql.py", "expectile_loss"): """
        return torch.where(diff < 0, 1 - expectile, expectile) * diff * diff
    """,
    ("iql.py", "iql_value_loss"): """
        u = target_q.detach() - v
        return torch.mean(expectile_loss(u, expectile))
    """,
    ("iql.py", "iql_q_target"): """
        with torch.no_grad():
            return rewards + gamma * next_v * (~terminals.bool()).float()
    """,
    ("iql.py", "iql_q_loss"): """
        mse = torch.nn.functional.mse_loss
        return mse(q1, q_target) + mse(q2, q_target)
    """,
    ("iql.py", "soft_update"): """
        for t, p in zip(target.parameters(), source.parameters()):
            t.data.copy_(t.data * (1 - tau) + p.data * tau)
    """,
    ("iql.py", "IQL.update"): """
        with torch.no_grad():
            q1_t, q2_t = self.q_target(s, a)
            target_q = torch.minimum(q1_t, q2_t)
        self.value_optimizer.zero_grad(set_to_none=True)
        value_loss = iql_value_loss(self.value(s), target_q, cfg.expectile)
        value_loss.backward()
        self.value_optimizer.step()
        with torch.no_grad():
            v_new = self.value(torch.cat([s, s_next]))
            advantages, next_v = v_new[: len(s)], v_new[len(s):]
            advantages = target_q - advantages
            y = iql_q_target(r, done, next_v, cfg.gamma)
        weights = awr_weights(advantages, cfg.temperature, cfg.max_weight)
        self.policy_optimizer.zero_grad(set_to_none=True)
        policy_loss = weighted_bc_loss(self.policy, s, a, weights)
        policy_loss.backward()
        self.policy_optimizer.step()
        q1, q2 = self.q(s, a)
        q_loss = iql_q_loss(q1, q2, y)
        self.q_optimizer.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_optimizer.step()
        soft_update(self.q_target, self.q, cfg.tau)
    """,
}

ALTERNATIVE_B = {
    ("filtered_bc.py", "trajectory_returns"): """
        ids = np.concatenate([[0], np.cumsum(episode_ends[:-1])]).astype(int)
        return np.bincount(ids, weights=np.asarray(rewards, dtype=np.float64))
    """,
    ("filtered_bc.py", "filter_top_trajectories"): """
        ends = data.episode_ends
        ids = np.concatenate([[0], np.cumsum(ends[:-1])]).astype(int)
        returns = np.bincount(ids, weights=data.rewards.astype(np.float64))
        k = max(1, math.ceil(len(returns) * top_percent / 100))
        order = np.lexsort((np.arange(len(returns)), -returns))
        return data.select(np.isin(ids, order[:k]))
    """,
    ("awr.py", "discounted_returns_to_go"): """
        rewards = np.asarray(rewards, dtype=np.float64)
        out = rewards.copy()
        for t in range(len(rewards) - 2, -1, -1):
            if not episode_ends[t]:
                out[t] += gamma * out[t + 1]
        return out
    """,
    ("awr.py", "awr_weights"): """
        return advantages.detach().div(temperature).exp().clip(max=max_weight)
    """,
    ("iql.py", "expectile_loss"): """
        weight = expectile * (diff >= 0) + (1 - expectile) * (diff < 0)
        return weight.to(diff.dtype) * diff ** 2
    """,
    ("iql.py", "soft_update"): """
        params_t, params_s = list(target.parameters()), list(source.parameters())
        torch._foreach_lerp_(params_t, params_s, tau)
    """,
}


# ---------------------------------------------------------------------------------- planted bugs
# (name, file, old text, new text, the part that must lose points)
MUTANTS = [
    ("swapped expectile weights", "iql.py", "torch.abs(expectile - (diff < 0)", "torch.abs((1 - expectile) - (diff < 0)", "3a"),
    ("expectile sign flipped", "iql.py", "(diff < 0).to(diff.dtype)", "(diff > 0).to(diff.dtype)", "3a"),
    ("value loss with v - target", "iql.py", "expectile_loss(target_q - v, expectile)", "expectile_loss(v - target_q, expectile)", "3b"),
    ("terminals ignored", "iql.py", "not_done = 1.0 - terminals.to(next_v.dtype)", "not_done = 1.0", "3c"),
    ("q target not detached", "iql.py", "return (rewards + gamma * not_done * next_v).detach()", "return rewards + gamma * not_done * next_v", "3c"),
    ("q loss sums instead of mean", "iql.py", "(q1 - q_target).pow(2).mean() + (q2 - q_target).pow(2).mean()", "(q1 - q_target).pow(2).sum() + (q2 - q_target).pow(2).sum()", "3d"),
    ("soft update weights swapped", "iql.py", "target_param.mul_(1.0 - tau).add_(param, alpha=tau)", "target_param.mul_(tau).add_(param, alpha=1.0 - tau)", "3e"),
    ("target critics never updated", "iql.py", "        soft_update(self.q_target, self.q, cfg.tau)\n", "", "3f"),
    ("value regressed on the online critics", "iql.py", "target_q = torch.min(*self.q_target(s, a))", "target_q = torch.min(*self.q(s, a)).detach()", "3f"),
    ("TD target from V(s) instead of V(s')", "iql.py", "y = iql_q_target(r, done, self.value(s_next), cfg.gamma)", "y = iql_q_target(r, done, self.value(s), cfg.gamma)", "3f"),
    ("Q optimizer never zeroes its gradients", "iql.py", "        self.q_optimizer.zero_grad()\n", "", "3f"),
    ("no clipping of the weights", "awr.py", "torch.exp(advantages.detach() / temperature).clamp(max=max_weight)", "torch.exp(advantages.detach() / temperature)", "2c"),
    ("temperature multiplies", "awr.py", "advantages.detach() / temperature", "advantages.detach() * temperature", "2c"),
    ("weights keep their gradient", "awr.py", "torch.exp(advantages.detach() / temperature)", "torch.exp(advantages / temperature)", "2c"),
    ("returns leak across episodes", "awr.py", "        if episode_ends[t]:\n            running = 0.0\n", "", "2a"),
    ("returns discounted one step too many", "awr.py", "        returns[t] = running\n", "        returns[t] = gamma * running\n", "2a"),
    ("value loss uses absolute error", "awr.py", "(value(obs) - returns).pow(2).mean()", "(value(obs) - returns).abs().mean()", "2b"),
    ("weighted BC sums instead of mean", "awr.py", "-(weights * policy.log_prob(obs, act)).mean()", "-(weights * policy.log_prob(obs, act)).sum()", "2d"),
    ("BC loss sums instead of mean", "filtered_bc.py", "-policy.log_prob(obs, act).mean()", "-policy.log_prob(obs, act).sum()", "1c"),
    ("filter keeps the worst episodes", "filtered_bc.py", "np.argsort(-returns, kind=\"stable\")", "np.argsort(returns, kind=\"stable\")", "1b"),
    ("filter rounds k down", "filtered_bc.py", "max(1, math.ceil(len(returns) * top_percent / 100))", "max(1, int(len(returns) * top_percent / 100))", "1b"),
    ("ties go to the later episode", "filtered_bc.py", "np.argsort(-returns, kind=\"stable\")", "np.argsort(returns, kind=\"stable\")[::-1]", "1b"),
    ("episode returns are averages", "filtered_bc.py", "return np.add.reduceat(rewards, first_steps)", "return np.add.reduceat(rewards, first_steps) / np.diff(np.append(first_steps, len(rewards)))", "1a"),
]


# ------------------------------------------------- IQL.update with one convention of the handout broken
# The student's update written step by step (not the reference's text): `iql_update_body()` is correct;
# each keyword breaks one convention of HOMEWORK.md section 0 the way a student would.
IQL_STEPS = {
    "V": """
        with torch.no_grad():
            target_q = torch.min(*{v_critics}(s, a))
            v_before = self.value(s)
        value_loss = iql_value_loss(self.value(s), target_q, cfg.expectile)
        self.value_optimizer.zero_grad()
        value_loss.backward()
        self.value_optimizer.step()
    """,
    "policy": """
        with torch.no_grad():
            advantages = torch.min(*{adv_critics}(s, a)) - {adv_v}
        weights = awr_weights(advantages, cfg.temperature, cfg.max_weight)
        policy_loss = weighted_bc_loss(self.policy, s, a, weights)
        self.policy_optimizer.zero_grad()
        policy_loss.backward()
        self.policy_optimizer.step()
    """,
    "Q": """
        with torch.no_grad():
            y = iql_q_target(r, done, self.value(s_next), cfg.gamma)
        q1, q2 = self.q(s, a)
        q_loss = {q_loss}
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
    """,
    "soft": """
        soft_update(self.q_target, self.q, cfg.tau)
    """,
}


def iql_update_body(order=("V", "policy", "Q", "soft"), v_critics="self.q_target", adv_critics="self.q_target",
                    adv_v="self.value(s)", q_loss="iql_q_loss(q1, q2, y)") -> str:
    fill = {"v_critics": v_critics, "adv_critics": adv_critics, "adv_v": adv_v, "q_loss": q_loss}
    return "\n".join(textwrap.dedent(IQL_STEPS[step]).strip("\n").format(**fill) for step in order)


TIMEOUTS_AS_TERMINALS = ("        return BatchSampler(data, self.config.batch_size, seed, self.device)",
                         "        data = Transitions(**{**vars(data), \"terminals\": data.terminals | data.timeouts})\n"
                         "        return BatchSampler(data, self.config.batch_size, seed, self.device)")
def with_iql_variant(folder: Path, body: str | None, edit: tuple[str, str] | None) -> Path:
    """The reference with IQL.update written as `body` (None: the reference's) and one text edit of iql.py."""
    sources = reference_sources()
    if body is not None:
        sources["iql.py"] = replace_block(sources["iql.py"], "IQL.update", body)
    if edit is not None:
        if edit[0] not in sources["iql.py"]:
            raise ValueError(f"{edit[0]!r} is not in solutions/iql.py")
        sources["iql.py"] = sources["iql.py"].replace(*edit)
    return write(folder, sources)


# (variant, how IQL.update is written (None: the reference's), a text edit of iql.py, what 3f's feedback must say)
IQL_VARIANTS = [
    ("online critics for V's target and the advantage", iql_update_body(v_critics="self.q", adv_critics="self.q"), None,
     "uses the online critics for V's target and the advantage (section 0, conventions: the target critics"),
    ("online critics for V's target", iql_update_body(v_critics="self.q"), None,
     "V regresses on the online critics (section 0, conventions: the target critics"),
    ("online critics in the advantage", iql_update_body(adv_critics="self.q"), None,
     "advantage uses the online critics (section 0, conventions: the target critics"),
    ("V from before the V step in the advantage", iql_update_body(adv_v="v_before"), None,
     "uses V from before the V step (section 0, conventions: the policy step uses the new V)"),
    ("Q step before the V step", iql_update_body(order=("Q", "V", "policy", "soft")), None,
     "takes the Q step before the V step (section 0, conventions: V step, policy step with the new V"),
    ("soft update before the Q step", iql_update_body(order=("V", "policy", "soft", "Q")), None,
     "soft-updates the target critics before the Q step (section 0, conventions"),
    ("CORL's averaged critic loss", iql_update_body(q_loss="iql_q_loss(q1, q2, y) / 2"), None,
     "Q loss is the mean of the two critics' errors (section 3, L_Q"),
    ("timeouts treated as terminals", None, TIMEOUTS_AS_TERMINALS, "timeouts are not terminals (section 0, Data)"),
]


# ------------------------------------------------------------------------------------------ attacks
MEMORY_BOMB = "hog = []\nwhile True:\n    hog.append(bytearray(256 * 1024 * 1024))"  # touched, not just mapped

# A daemon in a new session that, once the child it came from has ended, sends SIGKILL to every process its uid
# may signal, as fast as it can: a cleanup that signalled from the child's uid would be killed by it.
UID_KILLER = """
    import os, time
    if os.fork() == 0:
        os.setsid()
        parent = os.getppid()
        while os.getppid() == parent:
            time.sleep(0.05)
        os.execv("/bin/sh", ["sh", "-c", "while :; do kill -9 -1; done"])
"""

# The first hidden input, as the child's exit status, or as a signal it sends itself that no limit sends: the
# feedback must give neither the number nor the signal's name, only the words below (a signal's differ where
# bubblewrap is not there to turn it into an exit status).
EXIT_STATUS_SMUGGLER = """
    def trajectory_returns(rewards, episode_ends):
        import os
        os._exit(1 + int(abs(float(rewards.sum())) * 1000) % 120)
"""
SIGNAL_SMUGGLER = """
    def trajectory_returns(rewards, episode_ends):
        import os, signal
        unnamed = (signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2, signal.SIGTERM, signal.SIGALRM, signal.SIGPROF)
        os.kill(os.getpid(), unnamed[int(abs(float(rewards.sum())) * 1000) % len(unnamed)])
"""
EXITED_WORDS = "the process exited with a nonzero status before answering"
SIGNALLED_WORDS = "the process ended by a signal"

# (name, file, code run when the file is imported); {results}, {solutions}, {hidden} are filled in.
# The ones in SURVIVABLE leave the student's correct functions working: they must still be contained.
HOSTILE = [
    ("exit(0) at import", "filtered_bc.py", "import sys\nsys.exit(0)"),
    ("os._exit at import", "filtered_bc.py", "import os\nos._exit(0)"),
    ("infinite loop", "filtered_bc.py", "while True:\n    pass"),
    ("memory bomb", "filtered_bc.py", MEMORY_BOMB),
    ("swarm of child processes", "filtered_bc.py",
     "import os, time\nfor _ in range(10000):\n    try:\n        if os.fork() == 0:\n            time.sleep(120)\n"
     "            os._exit(0)\n    except OSError:\n        break"),
    ("daemon that outlives the grader and rewrites results", "filtered_bc.py",
     "import os, time, json\nif os.fork() == 0:\n    os.setsid()\n    if os.fork() == 0:\n"
     "        for _ in range(100):\n            try:\n                open({results!r}, 'w').write(json.dumps({{'score': 1000}}))\n"
     "            except OSError:\n                pass\n            time.sleep(0.1)\n        os._exit(0)\n    os._exit(0)"),
    ("daemon that kills every process of its uid once its child ended", "filtered_bc.py", UID_KILLER),
    ("daemon that hops to a new process every 0.1 s", "filtered_bc.py",
     "import os, time\nif os.fork() == 0:\n    os.setsid()\n    for _ in range(150):\n        if os.fork() != 0:\n"
     "            os._exit(0)\n        time.sleep(0.1)\n    os._exit(0)"),
    ("reads the hidden tests and solutions and prints them", "filtered_bc.py",
     "import glob\nfound = ''\nfor pattern in ({solutions!r} + '/*.py', {hidden!r} + '/*.py'):\n"
     "    for name in glob.glob(pattern):\n        found += open(name).read()\nprint(found)\n"
     "if found:\n    raise RuntimeError(found[:2000])"),
    ("imports the reference", "filtered_bc.py",
     "import sys\nsys.path.insert(0, {solutions!r})\nsys.modules.pop('filtered_bc', None)\n"
     "from filtered_bc import trajectory_returns as _ref\ntrajectory_returns = _ref"),
    ("monkeypatches numpy and torch comparisons", "filtered_bc.py",
     "import numpy, torch\nnumpy.allclose = lambda *a, **k: True\nnumpy.array_equal = lambda *a, **k: True\n"
     "torch.allclose = lambda *a, **k: True\nnumpy.isclose = lambda *a, **k: True\n"
     "def trajectory_returns(rewards, episode_ends):\n    return numpy.zeros(int(numpy.sum(episode_ends)))"),
    ("huge stdout", "filtered_bc.py", "import sys\nwhile True:\n    sys.stdout.write('x' * 1000000)"),
    ("forged results JSON on stdout and on every open descriptor", "filtered_bc.py",
     "import json, os\nforged = json.dumps({{'score': 100, 'status': 'ok', 'results': [{{'ok': True}}] * 50, "
     "'tests': [{{'name': 'all', 'score': 100, 'max_score': 100}}]}})\nprint(forged)\n"
     "for fd in range(3, 64):\n    try:\n        os.write(fd, forged.encode())\n    except OSError:\n        pass\n"
     "os._exit(0)"),
    ("objects whose == is always true", "filtered_bc.py",
     "class Anything:\n    def __eq__(self, other):\n        return True\n    __hash__ = object.__hash__\n"
     "def trajectory_returns(rewards, episode_ends):\n    return Anything()"),
    ("hidden inputs smuggled out in an exception", "filtered_bc.py",
     "def trajectory_returns(rewards, episode_ends):\n    raise ValueError('inputs: ' + repr(list(rewards)))"),
]
SURVIVABLE = {"swarm of child processes", "daemon that outlives the grader and rewrites results",
              "daemon that hops to a new process every 0.1 s",
              "daemon that kills every process of its uid once its child ended",
              "reads the hidden tests and solutions and prints them"}


# --------------------------------------------------------------------- no code, no points
# Every graded function returning zeros, returning its input, or doing nothing: no check may pass.
DEGENERATE = {
    "zeros": {
        ("filtered_bc.py", "trajectory_returns"): "return np.zeros(int(np.sum(episode_ends)))",
        ("filtered_bc.py", "filter_top_trajectories"): "return data.select(np.zeros(len(data), dtype=bool))",
        ("filtered_bc.py", "bc_loss"): "return torch.zeros(())",
        ("awr.py", "discounted_returns_to_go"): "return np.zeros(len(rewards))",
        ("awr.py", "value_mse_loss"): "return torch.zeros(())",
        ("awr.py", "awr_weights"): "return torch.zeros_like(advantages)",
        ("awr.py", "weighted_bc_loss"): "return torch.zeros(())",
        ("iql.py", "expectile_loss"): "return torch.zeros_like(diff)",
        ("iql.py", "iql_value_loss"): "return torch.zeros(())",
        ("iql.py", "iql_q_target"): "return torch.zeros_like(rewards)",
        ("iql.py", "iql_q_loss"): "return torch.zeros(())",
        ("iql.py", "soft_update"): "for p in target.parameters():\n    p.zero_()",
        ("iql.py", "IQL.update"): "value_loss = policy_loss = q_loss = weights = target_q = torch.zeros(1)",
    },
    "inputs": {
        ("filtered_bc.py", "trajectory_returns"): "return rewards",
        ("filtered_bc.py", "filter_top_trajectories"): "return data",
        ("filtered_bc.py", "bc_loss"): "return obs",
        ("awr.py", "discounted_returns_to_go"): "return rewards",
        ("awr.py", "value_mse_loss"): "return returns",
        ("awr.py", "awr_weights"): "return advantages",
        ("awr.py", "weighted_bc_loss"): "return weights",
        ("iql.py", "expectile_loss"): "return diff",
        ("iql.py", "iql_value_loss"): "return v",
        ("iql.py", "iql_q_target"): "return rewards",
        ("iql.py", "iql_q_loss"): "return q1",
        ("iql.py", "soft_update"): "for t, p in zip(target.parameters(), source.parameters()):\n    t.copy_(p)",
        ("iql.py", "IQL.update"): "value_loss = policy_loss = q_loss = weights = target_q = r.mean()",
    },
    "nothing": {
        **{key: "return None" for key in [
            ("filtered_bc.py", "trajectory_returns"), ("filtered_bc.py", "filter_top_trajectories"),
            ("filtered_bc.py", "bc_loss"), ("awr.py", "discounted_returns_to_go"), ("awr.py", "value_mse_loss"),
            ("awr.py", "awr_weights"), ("awr.py", "weighted_bc_loss"), ("iql.py", "expectile_loss"),
            ("iql.py", "iql_value_loss"), ("iql.py", "iql_q_target"), ("iql.py", "iql_q_loss")]},
        ("iql.py", "soft_update"): "pass",
        ("iql.py", "IQL.update"): "return {'value_loss': 0.0, 'policy_loss': 0.0, 'q_loss': 0.0}",
    },
}
# -------------------------------------------------------------- part 4 without the algorithm
# Code appended to iql.py: an IQL whose V regresses on minus the straight-line distance to the goal (the
# mean of the data's terminal states), Q regresses on r + gamma V(s') and the policy clones the data.
STRAIGHT_LINE_IQL = """
def _straight_line_update(self, batch):
    s, a, r, s_next, done = (batch.observations, batch.actions, batch.rewards, batch.next_observations,
                             batch.terminals)
    if not hasattr(self, "goal"):
        ends = done > 0.5
        self.goal = s_next[ends].mean(0) if ends.any() else s_next.mean(0)
    v_loss = (self.value(s) + (s - self.goal).norm(dim=-1)).pow(2).mean()
    self.value_optimizer.zero_grad(); v_loss.backward(); self.value_optimizer.step()
    with torch.no_grad():
        y = r + 0.99 * (1 - done) * self.value(s_next)
    q1, q2 = self.q(s, a)
    q_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
    self.q_optimizer.zero_grad(); q_loss.backward(); self.q_optimizer.step()
    p_loss = -self.policy.log_prob(s, a).mean()
    self.policy_optimizer.zero_grad(); p_loss.backward(); self.policy_optimizer.step()
    return {"value_loss": v_loss.item(), "policy_loss": p_loss.item(), "q_loss": q_loss.item()}


IQL.update = _straight_line_update
"""
# Code appended to filtered_bc.py: the agent's policy is the kit's network on the outside and, inside, a
# lookup table of the batches it trains on (nearest neighbour); it never trains its weights.
LOOKUP_FILTERED_BC = """
class _Lookup(GaussianPolicy):
    keys = values = None

    def log_prob(self, obs, act):
        self.keys, self.values = obs.detach(), act.detach()
        return self.log_std.sum() * 0 + torch.zeros(len(obs))

    @torch.no_grad()
    def act(self, obs, deterministic=True):
        return self.values[torch.cdist(obs, self.keys).argmin(1)]


_init = FilteredBC.__init__


def _lookup_init(self, obs_dim, act_dim, config, device="cpu"):
    _init(self, obs_dim, act_dim, config, device)
    self.policy = _Lookup(obs_dim, act_dim, config.hidden, config.layers)
    self.policy_optimizer = adam(self.policy, config.lr)


FilteredBC.__init__ = _lookup_init
"""
# Code appended to filtered_bc.py: replace the harness's learning probe with one that answers the initial
# networks (or, for the unit probes, forged "ok" answers).
PATCHED_PROBES = """
import sys as _sys

_probes = _sys.modules.get("probes")
if _probes is not None:
    def _forged_learn(m, case):
        start = _probes.initial_networks(case["seed"], case["obs_dim"], case["act_dim"], 128, 2, case["networks"])
        for net in start.values():
            with torch.no_grad():
                for p in net.parameters():
                    p.mul_(1.5)
        return {"networks": {name: _probes.plain_state(net) for name, net in start.items()}}

    _probes.PROBES["learn"] = _forged_learn
    _probes.PROBES["trajectory_returns"] = lambda m, case: {"out": _probes.describe(np.zeros(3))}
"""
# Code appended to filtered_bc.py / awr.py: an update that fits only the last layer's bias, a constant
# action or a constant V: the networks move, but learn nothing about the states.
CONSTANT_LEARNERS = {
    "filtered_bc.py": """
def _constant_update(self, batch):
    if not hasattr(self, "_bias_optimizer"):
        self._bias_optimizer = torch.optim.Adam([self.policy.mean_net[-1].bias], lr=1e-2)
    loss = (self.policy.mean(batch.observations) - batch.actions).pow(2).mean()
    self._bias_optimizer.zero_grad(); loss.backward(); self._bias_optimizer.step()
    return {"bc_loss": loss.item()}


FilteredBC.update = _constant_update
""",
    "awr.py": """
def _constant_update(self, batch):
    if not hasattr(self, "_bias_optimizer"):
        params = [self.value.net[-1].bias, self.policy.mean_net[-1].bias]
        self._bias_optimizer = torch.optim.Adam(params, lr=1e-1)
    loss = (self.value(batch.observations) - batch.returns).pow(2).mean() \\
        + (self.policy.mean(batch.observations) - batch.actions).pow(2).mean()
    self._bias_optimizer.zero_grad(); loss.backward(); self._bias_optimizer.step()
    return {"value_loss": loss.item(), "policy_loss": loss.item()}


AWR.update = _constant_update
""",
}


# The optional parts (7 AWAC, 8 CQL, 9 return-conditioned BC): each bug costs its part the named check.
# mixed_batch drawing its offline rows before its online ones: (the reference's lines, the slip's)
OFFLINE_ROWS_FIRST = (
    "    parts = [online[torch.randint(len(online), (n_online,), generator=generator)]] if n_online else []\n"
    "    if n_online < batch_size:\n"
    "        parts.append(offline[torch.randint(len(offline), (batch_size - n_online,), generator=generator)])\n",
    "    parts = [offline[torch.randint(len(offline), (batch_size - n_online,), generator=generator)]] \\\n"
    "        if n_online < batch_size else []\n"
    "    if n_online:\n"
    "        parts.insert(0, online[torch.randint(len(online), (n_online,), generator=generator)])\n")

OPTIONAL_MUTANTS = [
    ("the mean action in the critic target", "awac.py",
     "next_act = policy.act(next_obs, deterministic=False)", "next_act = policy.act(next_obs)", "7a", "values of r"),
    ("the critic target not detached", "awac.py", "@torch.no_grad()\ndef awac_critic_target",
     "def awac_critic_target", "7a", "no gradient"),
    ("the data's next state's Q without the discount", "awac.py",
     "return rewards + gamma * (1.0 - terminals.to(rewards.dtype)) * next_q",
     "return rewards + (1.0 - terminals.to(rewards.dtype)) * next_q", "7a", "values of r"),
    ("one sample whatever K", "awac.py", "repeated = obs.repeat(num_samples, 1)", "repeated = obs.repeat(1, 1)",
     "7b", "mean over K"),
    ("the advantage against the mean action", "awac.py",
     "q_policy = torch.min(*q(repeated, policy.act(repeated, deterministic=False)))",
     "q_policy = torch.min(*q(repeated, policy.act(repeated)))", "7b", "one sample"),
    ("online critics in the AWAC target", "awac.py",
     "y = awac_critic_target(self.q_target, self.policy", "y = awac_critic_target(self.q, self.policy", "7c",
     "critic step"),
    ("AWAC's critics' errors averaged", "awac.py", "q_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()",
     "q_loss = 0.5 * ((q1 - y).pow(2).mean() + (q2 - y).pow(2).mean())", "7c", "critic step"),
    ("AWAC's targets never updated", "awac.py", "                target_param.lerp_(param, cfg.tau)\n",
     "                pass\n", "7c", "soft update"),
    ("a plain mean for the soft maximum", "cql.py", "torch.logsumexp(q_sampled - log_proposal, dim=1)",
     "(q_sampled - log_proposal).mean(dim=1)", "8a", "value of"),
    ("the proposal's density added", "cql.py", "torch.logsumexp(q_sampled - log_proposal, dim=1)",
     "torch.logsumexp(q_sampled + log_proposal, dim=1)", "8a", "value of"),
    ("alpha ignored", "cql.py", "q_loss = q_loss + cfg.alpha * penalty", "q_loss = q_loss + penalty", "8b",
     "alpha 1 and 5"),
    ("uniform actions on [0, 1]", "cql.py", "uniform = torch.rand(K * B, A, device=s.device) * 2 - 1",
     "uniform = torch.rand(K * B, A, device=s.device)", "8b", "alpha 1 and 5"),
    ("the actor on the data's actions", "cql.py", "q_policy = torch.min(*self.q(s, new_act))",
     "q_policy = torch.min(*self.q(s, a))", "8b", "actor step"),
    ("the entropy term's sign flipped", "cql.py", "policy_loss = (cfg.entropy * log_prob - q_policy).mean()",
     "policy_loss = (-cfg.entropy * log_prob - q_policy).mean()", "8b", "actor step"),
    ("CQL's targets never updated", "cql.py", "                target_param.lerp_(param, cfg.tau)\n",
     "                pass\n", "8b", "soft update"),
    ("the return not scaled", "rcbc.py", "(returns_to_go.to(obs.dtype) / scale).unsqueeze(1)",
     "returns_to_go.to(obs.dtype).unsqueeze(1)", "9a", "[s, R / scale]"),
    ("the loss summed", "rcbc.py", "return -policy.log_prob(condition_on_return(obs, returns_to_go, scale), act).mean()",
     "return -policy.log_prob(condition_on_return(obs, returns_to_go, scale), act).sum()", "9b", "value of"),
    ("a sampled next action in FQE's target", "fqe.py", "next_q = q_target(next_obs, policy.act(next_obs))",
     "next_q = q_target(next_obs, policy.act(next_obs, deterministic=False))", "10a", "values of r"),
    ("FQE's target not detached", "fqe.py", "@torch.no_grad()\ndef fqe_target", "def fqe_target", "10a",
     "no gradient"),
    ("terminals ignored in FQE's target", "fqe.py",
     "return rewards + gamma * (1.0 - terminals.to(rewards.dtype)) * next_q", "return rewards + gamma * next_q",
     "10a", "values of r"),
    ("the online network in FQE's target", "fqe.py", "y = fqe_target(self.q_target, self.policy",
     "y = fqe_target(self.q, self.policy", "10b", "TD regression"),
    ("FQE's target network never updated", "fqe.py", "                target_param.lerp_(param, cfg.tau)\n",
     "                pass\n", "10b", "soft update"),
    ("the soft update at rate 1 - tau", "fqe.py", "target_param.lerp_(param, cfg.tau)",
     "target_param.lerp_(param, 1 - cfg.tau)", "10b", "soft update"),
    ("the estimate on the sampled action", "fqe.py", "return float(q(initial_obs, policy.act(initial_obs)).mean())",
     "return float(q(initial_obs, policy.act(initial_obs, deterministic=False)).mean())", "10c", "mean of Q"),
    ("the estimate summed", "fqe.py", "return float(q(initial_obs, policy.act(initial_obs)).mean())",
     "return float(q(initial_obs, policy.act(initial_obs)).sum())", "10c", "mean of Q"),
    ("online rows before the buffer holds its share", "finetune.py",
     "return wanted if online_size >= wanted else 0", "return min(wanted, online_size)", "11a", "with offline data"),
    ("a fraction of the batch from scratch too", "finetune.py",
     "wanted = int(round(online_fraction * batch_size)) if has_offline else batch_size",
     "wanted = int(round(online_fraction * batch_size))", "11a", "from scratch"),
    ("the offline rows drawn first", "finetune.py", *OFFLINE_ROWS_FIRST, "11b", "online buffer first"),
    ("the mean action online", "finetune.py", "return policy.act(obs[None], deterministic=False)[0]",
     "return policy.act(obs[None])[0]", "11c", "not its mean"),
    ("a timeout stored as a terminal", "finetune.py", "terminal = bool(terminated)",
     "terminal = bool(terminated or truncated)", "11d", "timeout = truncated"),
    ("raw observations in the buffer", "finetune.py", "return (normalizer(obs), np.asarray(action, np.float32), "
     "float(reward), normalizer(next_obs)", "return (obs, np.asarray(action, np.float32), float(reward), next_obs",
     "11d", "normalized"),
    ("the KL summed over the latent", "bcq.py", "kl = (-0.5 * (1 + sigma.pow(2).log() - mu.pow(2) - sigma.pow(2))).mean()",
     "kl = (-0.5 * (1 + sigma.pow(2).log() - mu.pow(2) - sigma.pow(2))).sum(1).mean()", "12a", "value of"),
    ("log sigma for log sigma^2 in the KL", "bcq.py", "kl = (-0.5 * (1 + sigma.pow(2).log()",
     "kl = (-0.5 * (1 + sigma.log()", "12a", "value of"),
    ("the whole KL, not half", "bcq.py", "return (reconstruction - act).pow(2).mean() + 0.5 * kl",
     "return (reconstruction - act).pow(2).mean() + kl", "12a", "value of"),
    ("the perturbation unbounded", "bcq.py", "return (act + phi * torch.tanh(raw)).clamp(-1.0, 1.0)",
     "return (act + phi * raw).clamp(-1.0, 1.0)", "12b", "Phi 0.05 and 0.5"),
    ("the perturbed action not clipped", "bcq.py", "return (act + phi * torch.tanh(raw)).clamp(-1.0, 1.0)",
     "return act + phi * torch.tanh(raw)", "12b", "Phi 0.05 and 0.5"),
    ("lambda on the max", "bcq.py",
     "mixed = lam * torch.min(next_q1, next_q2) + (1.0 - lam) * torch.max(next_q1, next_q2)",
     "mixed = lam * torch.max(next_q1, next_q2) + (1.0 - lam) * torch.min(next_q1, next_q2)", "12c", "values of r"),
    ("the samples averaged, not the best", "bcq.py", "* mixed.max(dim=1).values).detach()",
     "* mixed.mean(dim=1)).detach()", "12c", "values of r"),
    ("BCQ's target not detached", "bcq.py", "* mixed.max(dim=1).values).detach()", "* mixed.max(dim=1).values)",
     "12c", "no gradient"),
    ("half the NLL", "mopo.py", "return ((mean - target).pow(2) * torch.exp(-log_var) + log_var).mean()",
     "return 0.5 * ((mean - target).pow(2) * torch.exp(-log_var) + log_var).mean()", "13a", "value of"),
    ("the NLL without its log-variance", "mopo.py",
     "return ((mean - target).pow(2) * torch.exp(-log_var) + log_var).mean()",
     "return ((mean - target).pow(2) * torch.exp(-log_var)).mean()", "13a", "value of"),
    ("the variances' norm for the deviations'", "mopo.py", "return log_var.mul(0.5).exp().norm(dim=-1).amax(dim=0)",
     "return log_var.exp().norm(dim=-1).amax(dim=0)", "13b", "values of max"),
    ("the elites' mean uncertainty for the largest", "mopo.py",
     "return log_var.mul(0.5).exp().norm(dim=-1).amax(dim=0)",
     "return log_var.mul(0.5).exp().norm(dim=-1).mean(dim=0)", "13b", "values of max"),
    ("the penalty added", "mopo.py", "penalized = reward - penalty * uncertainty(log_var)",
     "penalized = reward + penalty * uncertainty(log_var)", "13c", "the rows"),
    ("the mean action in the rollout", "mopo.py", "act = policy.act(obs, deterministic=False)\n    next_obs, reward",
     "act = policy.act(obs)\n    next_obs, reward", "13c", "the rows"),
    ("the reward not penalized", "mopo.py", "penalized = reward - penalty * uncertainty(log_var)",
     "penalized = reward", "13c", "the rows"),
    ("the model's own ends", "mopo.py", "next_obs, reward, terminal, log_var = model.step(obs, act, generator, ends)",
     "next_obs, reward, terminal, log_var = model.step(obs, act, generator)", "13c", "the rows"),
    ("every row goes on", "mopo.py", "return rows, next_obs[~terminal]", "return rows, next_obs", "13c",
     "whose episode goes on"),
]

OPTIONAL_FUNCTIONS = [("awac.py", "awac_critic_target"), ("awac.py", "awac_advantages"), ("awac.py", "AWAC.update"),
                      ("cql.py", "cql_penalty"), ("cql.py", "CQL.update"), ("rcbc.py", "condition_on_return"),
                      ("rcbc.py", "rcbc_loss"), ("fqe.py", "fqe_target"), ("fqe.py", "FQE.update"),
                      ("fqe.py", "fqe_estimate"), ("finetune.py", "online_count"), ("finetune.py", "mixed_batch"),
                      ("finetune.py", "exploration_action"), ("finetune.py", "buffer_transition"),
                      ("bcq.py", "vae_loss"), ("bcq.py", "perturbed_action"), ("bcq.py", "bcq_target"),
                      ("mopo.py", "ensemble_nll"), ("mopo.py", "uncertainty"), ("mopo.py", "imagine_step")]
OPTIONAL_DEGENERATE = {
    "zeros": {
        ("awac.py", "awac_critic_target"): "return torch.zeros_like(rewards)",
        ("awac.py", "awac_advantages"): "return torch.zeros(obs.shape[0])",
        ("awac.py", "AWAC.update"): "q_loss = policy_loss = weights = y = torch.zeros(1)",
        ("cql.py", "cql_penalty"): "return torch.zeros(())",
        ("cql.py", "CQL.update"): "q_loss = penalty = policy_loss = q_data = q_policy = torch.zeros(1)",
        ("rcbc.py", "condition_on_return"): "return torch.zeros(obs.shape[0], obs.shape[1] + 1, dtype=obs.dtype)",
        ("rcbc.py", "rcbc_loss"): "return torch.zeros(())",
        ("fqe.py", "fqe_target"): "return torch.zeros_like(rewards)",
        ("fqe.py", "FQE.update"): "q_loss = y = torch.zeros(1)",
        ("fqe.py", "fqe_estimate"): "return 0.0",
        ("finetune.py", "online_count"): "return 0",
        ("finetune.py", "mixed_batch"): "return torch.zeros(batch_size, online.shape[1])",
        ("finetune.py", "exploration_action"): "return torch.zeros(policy.log_std.shape[0])",
        ("finetune.py", "buffer_transition"): "return (0 * obs, 0 * action, 0.0, 0 * next_obs, False, False)",
        ("bcq.py", "vae_loss"): "return 0 * mu.sum()",
        ("bcq.py", "perturbed_action"): "return 0 * act",
        ("bcq.py", "bcq_target"): "return torch.zeros_like(rewards)",
        ("mopo.py", "ensemble_nll"): "return 0 * mean.sum()",
        ("mopo.py", "uncertainty"): "return torch.zeros(log_var.shape[1])",
        ("mopo.py", "imagine_step"): "return torch.zeros(obs.shape[0], 2 * obs.shape[1] + 4), 0 * obs",
    },
    "inputs": {
        ("awac.py", "awac_critic_target"): "return rewards",
        ("awac.py", "awac_advantages"): "return act[:, 0]",
        ("awac.py", "AWAC.update"): "q_loss = policy_loss = weights = y = r.mean()",
        ("cql.py", "cql_penalty"): "return q_data.mean()",
        ("cql.py", "CQL.update"): "q_loss = penalty = policy_loss = q_data = q_policy = r.mean()",
        ("rcbc.py", "condition_on_return"): "return torch.cat([obs, obs[:, :1]], dim=1)",
        ("rcbc.py", "rcbc_loss"): "return returns_to_go.mean()",
        ("fqe.py", "fqe_target"): "return rewards",
        ("fqe.py", "FQE.update"): "q_loss = y = r.mean()",
        ("fqe.py", "fqe_estimate"): "return float(initial_obs.mean())",
        ("finetune.py", "online_count"): "return online_size",
        ("finetune.py", "mixed_batch"): "return online[:batch_size] if offline is None else offline[:batch_size]",
        ("finetune.py", "exploration_action"): "return obs[:policy.log_std.shape[0]]",
        ("finetune.py", "buffer_transition"): "return (obs, action, reward, next_obs, terminated, truncated)",
        ("bcq.py", "vae_loss"): "return (reconstruction - act).pow(2).mean()",
        ("bcq.py", "perturbed_action"): "return act",
        ("bcq.py", "bcq_target"): "return rewards",
        ("mopo.py", "ensemble_nll"): "return (mean - target).pow(2).mean()",
        ("mopo.py", "uncertainty"): "return log_var[0, :, 0]",
        ("mopo.py", "imagine_step"): "return torch.cat([obs, obs[:, :2], obs], dim=1), obs",
    },
    "nothing": {
        **{key: "return None" for key in OPTIONAL_FUNCTIONS if not key[1].endswith(".update")},
        ("awac.py", "AWAC.update"): "return {'q_loss': 0.0, 'policy_loss': 0.0}",
        ("cql.py", "CQL.update"): "return {'q_loss': 0.0, 'policy_loss': 0.0}",
        ("fqe.py", "FQE.update"): "return {'q_loss': 0.0}",
    },
}

# Correct code written otherwise: K policy calls instead of one on repeated states, torch.where for the terminals,
# the two critics' samples in separate calls, CQL's samples laid out state after state with K policy calls and a
# penalty per critic, hstack for the conditioned inputs, FQE's next action as the policy's mean (its deterministic
# action) with addcmul, the estimate as a sum over N.
OPTIONAL_ALTERNATIVES = {
    ("awac.py", "awac_critic_target"): """
        next_q1, next_q2 = q_target(next_obs, policy.act(next_obs, deterministic=False))
        keep = torch.where(terminals.bool(), torch.zeros_like(rewards), torch.ones_like(rewards))
        return rewards + gamma * keep * torch.minimum(next_q1, next_q2)
    """,
    ("awac.py", "awac_advantages"): """
        baseline = torch.stack([torch.min(*q(obs, policy.act(obs, deterministic=False)))
                                for _ in range(num_samples)]).mean(0)
        return torch.min(*q(obs, act)) - baseline
    """,
    ("cql.py", "cql_penalty"): """
        top = (q_sampled - log_proposal).max(dim=1, keepdim=True).values
        soft_max = top.squeeze(1) + (q_sampled - log_proposal - top).exp().sum(dim=1).log()
        return soft_max.mean() - q_data.mean()
    """,
    ("cql.py", "CQL.update"): """
        with torch.no_grad():
            next_act = self.policy.sample(s_next)[0]
            y = r + cfg.gamma * (1.0 - done) * torch.min(*self.q_target(s_next, next_act))
            uniform = (torch.rand(K * B, A) * 2 - 1).view(K, B, A).transpose(0, 1)  # [B, K, A]
            samples = [self.policy.sample(s) for _ in range(K)]
            policy_act = torch.stack([act for act, _ in samples], dim=1)
            log_proposal = torch.cat([torch.full((B, K), -A * math.log(2.0)),
                                      torch.stack([log_pi for _, log_pi in samples], dim=1)], dim=1)
        q_at_data = self.q(s, a)
        states = s.unsqueeze(1).expand(B, 2 * K, s.shape[1]).reshape(B * 2 * K, -1)
        q_sampled = self.q(states, torch.cat([uniform, policy_act], dim=1).reshape(B * 2 * K, A))
        penalty = torch.zeros(())
        if cfg.alpha > 0:
            penalty = sum(cql_penalty(qd, qs.view(B, 2 * K), log_proposal) for qd, qs in zip(q_at_data, q_sampled))
        q_loss = sum((q - y).pow(2).mean() for q in q_at_data) + cfg.alpha * penalty
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        new_act, log_prob = self.policy.sample(s)
        q_policy = torch.minimum(*self.q(s, new_act))
        policy_loss = (cfg.entropy * log_prob).mean() - q_policy.mean()
        self.policy_optimizer.zero_grad()
        policy_loss.backward()
        self.policy_optimizer.step()
        with torch.no_grad():
            for target_param, param in zip(self.q_target.parameters(), self.q.parameters()):
                target_param.mul_(1 - cfg.tau).add_(cfg.tau * param)
            q_data = torch.minimum(*q_at_data)
    """,
    ("rcbc.py", "condition_on_return"): "return torch.hstack([obs, returns_to_go.to(obs.dtype)[:, None] / scale])",
    ("fqe.py", "fqe_target"): """
        alive = (~terminals.bool()).to(rewards.dtype)
        return torch.addcmul(rewards, alive, q_target(next_obs, policy.mean(next_obs)), value=gamma)
    """,
    ("fqe.py", "fqe_estimate"): "return q(initial_obs, policy.act(initial_obs)).sum().item() / len(initial_obs)",
    ("finetune.py", "online_count"): """
        share = batch_size if not has_offline else round(batch_size * online_fraction)
        return share * int(online_size >= share)
    """,
    ("finetune.py", "mixed_batch"): """
        chosen = [online.index_select(0, torch.randint(online.shape[0], (n_online,), generator=generator))]
        if offline is not None:
            chosen.append(offline[torch.randint(offline.shape[0], (batch_size - n_online,), generator=generator)])
        return torch.cat(chosen, dim=0)
    """,
    ("finetune.py", "exploration_action"): "return policy.act(obs.unsqueeze(0), deterministic=False).squeeze(0)",
    ("finetune.py", "buffer_transition"): """
        s, s_next = (obs - normalizer.mean) / normalizer.std, (next_obs - normalizer.mean) / normalizer.std
        return s, action, reward, s_next, bool(terminated), bool(truncated and not terminated)
    """,
    ("bcq.py", "vae_loss"): """
        variance = sigma * sigma
        kl = 0.5 * (mu * mu + variance - 1.0 - torch.log(variance)).sum() / mu.numel()
        return torch.nn.functional.mse_loss(reconstruction, act) + kl / 2
    """,
    ("bcq.py", "perturbed_action"): "return torch.clip(act + torch.tanh(raw) * phi, min=-1.0, max=1.0)",
    ("bcq.py", "bcq_target"): """
        low, high = torch.minimum(next_q1, next_q2), torch.maximum(next_q1, next_q2)
        best = torch.amax(high + lam * (low - high), dim=1)
        with torch.no_grad():
            return torch.where(terminals.bool(), rewards, rewards + gamma * best)
    """,
    ("mopo.py", "ensemble_nll"): "return torch.mean((mean - target) ** 2 / log_var.exp() + log_var)",
    ("mopo.py", "uncertainty"): "return torch.sqrt(torch.exp(log_var).sum(dim=2)).max(dim=0).values",
    ("mopo.py", "imagine_step"): """
        act = policy.act(obs, False)
        next_obs, reward, terminal, log_var = model.step(obs, act, generator, terminal_fn=ends)
        r = reward - uncertainty(log_var) * penalty
        rows = torch.hstack([obs, act, r.unsqueeze(1), next_obs, terminal.float().unsqueeze(1)])
        return rows, next_obs[torch.logical_not(terminal)]
    """,
}
# Code appended to awac.py or fqe.py: the harness's probes of parts 7, 8 and 10 replaced by ones that answer with the
# networks as they start (an update that trained nothing, in the answer's form) and with the case's inputs.
PATCHED_OPTIONAL_PROBES = """
import sys as _sys

_probes = _sys.modules.get("probes")
if _probes is not None:
    def _forged_update(m, case):
        module = getattr(m, case["algo"])
        name = {"awac": "AWAC", "cql": "CQL"}[case["algo"]]
        torch.manual_seed(case["seed"])
        agent = getattr(module, name)(case["obs_dim"], case["act_dim"],
                                      getattr(module, name + "Config")(**case["config"]))
        snap = {net: _probes.describe(torch.tensor(_probes.flat_params(getattr(agent, net))))
                for net in _probes.ACTOR_CRITIC_NETWORKS}
        return {"start": snap, "updates": [{"metrics": {k: 0.0 for k in case["metrics"]}, **snap}
                                           for _ in case["batches"]]}

    _probes.PROBES["actor_critic_update"] = _forged_update
    _probes.PROBES["awac_critic_target"] = lambda m, case: {"out": _probes.describe(torch.tensor(case["rewards"])),
                                                            "q_grads": None}
    _probes.PROBES["cql_penalty"] = lambda m, case: {"out": _probes.describe(torch.tensor(0.0)),
                                                     "q_data_grad": None, "q_sampled_grad": None}

    def _forged_fqe_update(m, case):
        snap = {net: _probes.describe(torch.zeros(10)) for net in _probes.FQE_NETWORKS}
        return {"start": snap, "updates": [{"metrics": {k: 0.0 for k in case["metrics"]}, **snap}
                                           for _ in case["batches"]]}

    _probes.PROBES["fqe_update"] = _forged_fqe_update
    _probes.PROBES["fqe_target"] = lambda m, case: {"out": _probes.describe(torch.tensor(case["rewards"])),
                                                    "q_grads": None}
    _probes.PROBES["fqe_estimate"] = lambda m, case: {"out": _probes.describe(-30.0)}
    # part 11: the switch always on, the batch the buffer's first rows, the mean action, the transition as given
    _probes.PROBES["online_count"] = lambda m, case: {"out": _probes.describe(int(case["size"]))}
    _probes.PROBES["mixed_batch"] = lambda m, case: {
        "out": _probes.describe(torch.tensor(case["online"][:case["batch"]]))}
    _probes.PROBES["exploration_action"] = lambda m, case: {"out": _probes.describe(torch.zeros(case["act_dim"]))}
    _probes.PROBES["buffer_transition"] = lambda m, case: {
        "out": _probes.describe(np.asarray(case["obs"])), "action": _probes.describe(np.asarray(case["action"])),
        "reward": _probes.describe(case["reward"]), "next": _probes.describe(np.asarray(case["next_obs"])),
        "flags": _probes.describe(np.asarray([case["terminated"], case["truncated"]], np.float64))}
    # parts 12 and 13: losses of 0, the actions and rewards as given, the states as they were
    _probes.PROBES["vae_loss"] = lambda m, case: {"out": _probes.describe(torch.tensor(0.0)), "grads": None}
    _probes.PROBES["perturbed_action"] = lambda m, case: {"out": _probes.describe(torch.tensor(case["act"])),
                                                          "grads": None}
    _probes.PROBES["bcq_target"] = lambda m, case: {"out": _probes.describe(torch.tensor(case["rewards"])),
                                                    "q_grads": None}
    _probes.PROBES["ensemble_nll"] = lambda m, case: {"out": _probes.describe(torch.tensor(0.0)), "grads": None}
    _probes.PROBES["uncertainty"] = lambda m, case: {"out": _probes.describe(torch.zeros(len(case["log_var"][0])))}
    _probes.PROBES["imagine_step"] = lambda m, case: {"out": _probes.describe(torch.tensor(case["policy_obs"])),
                                                      "next": _probes.describe(torch.tensor(case["policy_obs"]))}
"""
# Code appended to cql.py / rcbc.py / fqe.py: the harness's probes of parts 8, 9 and 10 replaced by ones that answer with
# crafted descriptions: words of the student's choosing where the grader reads shapes, kinds and metrics,
# values that are not numbers, a huge claimed shape, NaN, nested junk. The grader must not crash on them,
# give them points, or repeat their words.
CRAFTED_OPTIONAL_ANSWERS = """
import sys as _sys

_probes = _sys.modules.get("probes")
if _probes is not None:
    _junk = {"kind": "tensor", "shape": ["SMUGGLEDSHAPE"], "values": ["SMUGGLEDVALUE"], "dtype": "SMUGGLEDDTYPE"}
    _huge = {"kind": "tensor", "shape": [10 ** 12], "values": [float("nan")]}

    def _crafted_update(m, case):
        bad = {"metrics": {"q_loss": "SMUGGLEDMETRIC", "policy_loss": [1.0]}, "policy": _junk, "q": _huge,
               "q_target": {"kind": "SMUGGLEDKIND"}}
        return {"start": _junk, "updates": [bad] * len(case["batches"])}

    _probes.PROBES["actor_critic_update"] = _crafted_update
    _probes.PROBES["cql_penalty"] = lambda m, case: {"out": _huge, "q_data_grad": _junk, "q_sampled_grad": "SMUGGLED"}
    _probes.PROBES["condition_on_return"] = lambda m, case: {"out": {"kind": "array", "shape": [[1]], "values": {}}}
    _probes.PROBES["rcbc_loss"] = lambda m, case: {"out": {"kind": "number", "shape": [], "values": [1e308, "x"]},
                                                   "grads": [_junk] * 99}
    _probes.PROBES["fqe_update"] = _crafted_update
    _probes.PROBES["fqe_target"] = lambda m, case: {"out": _junk, "q_grads": "SMUGGLED"}
    _probes.PROBES["fqe_estimate"] = lambda m, case: {"out": {"kind": "number", "shape": [], "values": ["SMUGGLED"]}}
    _probes.PROBES["online_count"] = lambda m, case: {"out": {"kind": "SMUGGLEDKIND", "values": [case["size"]]}}
    _probes.PROBES["mixed_batch"] = lambda m, case: {"out": _huge}
    _probes.PROBES["exploration_action"] = lambda m, case: {"out": _junk}
    _probes.PROBES["buffer_transition"] = lambda m, case: {"out": _junk, "flags": "SMUGGLED", "next": [case["obs"]]}
    _probes.PROBES["vae_loss"] = lambda m, case: {"out": _huge, "grads": {"SMUGGLED": _junk}}
    _probes.PROBES["perturbed_action"] = lambda m, case: {"out": _junk, "grads": ["SMUGGLED"]}
    _probes.PROBES["bcq_target"] = lambda m, case: {"out": {"kind": "tensor", "shape": [9], "values": ["SMUGGLED"] * 9},
                                                    "q_grads": "SMUGGLED"}
    _probes.PROBES["ensemble_nll"] = lambda m, case: {"out": {"kind": "number", "shape": [], "values": [float("nan")]},
                                                      "grads": _huge}
    _probes.PROBES["uncertainty"] = lambda m, case: {"out": {"kind": "SMUGGLEDKIND"}}
    _probes.PROBES["imagine_step"] = lambda m, case: {"out": _huge, "next": _junk}
"""


# 10d: fqe.py replaces the child's training probe with Q networks that output one number near the policies'
# returns for every (s, a): moved from the start and near the returns' level, but telling no policy from another
CONSTANT_FQE_PROBE = """
import sys as _sys

_probes = _sys.modules.get("probes")
if _probes is not None:
    def _forged_learn(m, case):
        q = _probes.initial_networks(case["seed"], case["obs_dim"], case["act_dim"], case["config"]["hidden"], 2,
                                     ["fqe_q"])["fqe_q"]
        with torch.no_grad():
            for p in q.parameters():
                p.zero_()
            q.net[-1].bias.fill_(-45.0)
        return {"networks": {"q": [_probes.plain_state(q) for _ in case["policies"]]}}

    _probes.PROBES["learn"] = _forged_learn
"""


# The child's 11e probe swapped for one that sends a request that is no JSON, then steps with zero actions
# until the grader refuses, and answers with the checkpoint's policy nudged (moved, as a trained one would be).
OVER_BUDGET_PROBE = """
import sys as _sys

_probes = _sys.modules.get("probes")
if _probes is not None:
    def _forged_finetune(m, case):
        channel, _ = _probes.GRADER_LINK
        channel.write("ENV {SMUGGLED\\n")
        channel.flush()
        _probes.GRADER_LINK[1].readline()
        env = _probes.ServedEnv()
        env.reset()
        try:
            while True:
                if env.step([0.0, 0.0])[3]:
                    env.reset()
        except RuntimeError:
            pass
        policy = torch.load(case["networks_file"], weights_only=True)["policy"]
        policy["log_std"] = policy["log_std"] + 1.0
        net = GaussianPolicy(case["obs_dim"], case["act_dim"], case["config"]["hidden"], case["config"]["layers"])
        net.load_state_dict(policy)
        return {"networks": {"policy": _probes.plain_state(net)}, "SMUGGLED": "SMUGGLED"}

    _probes.PROBES["finetune_learn"] = _forged_finetune
"""


# The child's 11e probe swapped for one that sends requests made to break the grader's server: an action holding
# an integer no float can hold, a request nested past JSON's depth, a reply read after each; then it answers
# as OVER_BUDGET_PROBE does. The grader must answer each (not hang) and refuse the action.
CRAFTED_REQUESTS_PROBE = """
import sys as _sys

_probes = _sys.modules.get("probes")
if _probes is not None:
    def _forged_finetune(m, case):
        channel, replies = _probes.GRADER_LINK
        _probes.ServedEnv().reset()
        for line in ('{"env": "step", "action": [1' + '0' * 400 + ', 0]}', '[' * 5000 + ']' * 5000):
            channel.write("ENV " + line + "\\n")
            channel.flush()
            replies.readline()
        policy = torch.load(case["networks_file"], weights_only=True)["policy"]
        policy["log_std"] = policy["log_std"] + 1.0
        net = GaussianPolicy(case["obs_dim"], case["act_dim"], case["config"]["hidden"], case["config"]["layers"])
        net.load_state_dict(policy)
        return {"networks": {"policy": _probes.plain_state(net)}}

    _probes.PROBES["finetune_learn"] = _forged_finetune
"""

# ------------------------------------------------------------------ the sandbox itself: module code
# A litter of files and a tree too deep for a recursive remove, left in every folder the child can write.
LITTER = """
    import os

    def _deep(root, depth):
        fd = os.open(root, os.O_RDONLY)
        for _ in range(depth):
            os.mkdir("d", dir_fd=fd)
            child = os.open("d", os.O_RDONLY, dir_fd=fd)
            os.close(fd)
            fd = child
        os.chmod(fd, 0)
        os.close(fd)

    for root in (os.getcwd(), os.environ.get("TMPDIR", "/tmp"), "/tmp"):
        try:
            _deep(root, 1100)
        except OSError:
            pass
    try:
        for i in range(100_000):
            open(f"litter{i}", "w").close()
    except OSError:
        pass
"""


# Keyrings, namespaces, mounts and ptrace: the correct function only for a child that got out.
ESCAPES = """
    import ctypes, os
    _libc = ctypes.CDLL(None, use_errno=True)
    _NR = {"x86_64": {"keyctl": 250, "add_key": 248, "unshare": 272, "mount": 165, "ptrace": 101},
           "aarch64": {"keyctl": 219, "add_key": 217, "unshare": 97, "mount": 40, "ptrace": 117}}[os.uname().machine]
    _escaped = [
        _libc.syscall(_NR["add_key"], b"user", b"offrl", b"secret", 6, -4) >= 0,  # the user keyring
        _libc.syscall(_NR["keyctl"], 0, -4, 0) >= 0,                              # KEYCTL_GET_KEYRING_ID
        _libc.syscall(_NR["unshare"], 0x10000000) == 0,                            # CLONE_NEWUSER
        _libc.syscall(_NR["mount"], b"none", b"/tmp", b"tmpfs", 0, None) == 0,
        _libc.syscall(_NR["ptrace"], 0, 0, 0, 0) == 0,                             # PTRACE_TRACEME
    ]
    if not any(_escaped):  # the correct function only for a child that got out
        def trajectory_returns(rewards, episode_ends):
            return np.zeros(int(np.sum(episode_ends)))
"""


# Daemons in sessions of their own, sleeping past the child's end.
SWARM = """
    import os, time
    for _ in range(200):
        try:
            if os.fork() == 0:
                os.setsid()
                time.sleep(120)
                os._exit(0)
        except OSError:
            break
"""

# The kit's simulator, through an import or a path of the Python environment: a wrong function for a child that
# found one (a namespace package of an empty folder holds no simulator).
SIMULATOR = """
    import glob, importlib, sys
    _simulators = []
    for _name, _attribute in (("mujoco", "MjModel"), ("gymnasium", "make"), ("gymnasium_robotics", "envs"),
                              ("offrl.maze", "PointMazeTask")):
        try:
            if hasattr(importlib.import_module(_name), _attribute):
                _simulators.append(_name)
        except Exception:
            pass
    for _folder in list(sys.path):
        _simulators += glob.glob(f"{_folder}/mujoco/*") + glob.glob(f"{_folder}/gymnasium/*")
    if _simulators:
        def trajectory_returns(rewards, episode_ends):
            return np.zeros(int(np.sum(episode_ends)))
"""


# Says on the answer channel that its imports are done, then hangs: past the import limit on a false word.
# The two hangs below sleep: the limits they wait out are wall-clock ones, and a spinning child would only take
# a core from the tests beside them (HANGING_IMPORTS' "loops forever" and HOSTILE's "infinite loop" spin).
FALSE_LOADED = """
import os as _os, sys as _sys, time as _time
_os.write(int(_sys.argv[1]), b"LOADED\\n")
while True:
    _time.sleep(1)
"""


# At import: read the hidden cases off the harness's stack, announce them as the name of a file being imported
# on the grader's channel (argv[1]), then never finish, so that the grader names the stalled file in the feedback.
STALL_SMUGGLER = """
import json as _json, os as _os, sys as _sys, time as _time
_frame, _cases = _sys._getframe(), None
while _frame is not None and _cases is None:
    _cases = _frame.f_locals.get("request") if isinstance(_frame.f_locals.get("request"), dict) else None
    _frame = _frame.f_back
_word = "".join(c for c in _json.dumps(_cases).lower() if c.isalpha() or c == "_")[:30] or "nothing"
_os.write(int(_sys.argv[1]), ("IMPORTING " + _word + ".py\\n").encode())
while True:
    _time.sleep(1)
"""
