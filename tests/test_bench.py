"""The throughput benchmark (`make bench`'s first half) on a tiny budget: its JSON and the README's table."""

import json

import torch

from conftest import make_transitions
from offrl import bench
from test_handout import tool


def test_the_benchmark_writes_every_setting_and_prints_the_readme_table(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--steps", "5", "--threads", "1", "--hidden", "32", "--load", "0", "1",
                       "--algos", "bc", "iql", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    settings = {(r["algo"], r["hidden"], r["threads"], r["load"]) for r in written["updates"]}
    assert settings == {(a, 32, 1, load) for a in ("bc", "iql") for load in (0, 1)}
    assert all(r["steps_per_second"] > 0 for r in written["updates"])
    assert written["iql_matmul_floor"]["32"]["steps_per_second"] > 0
    assert set(written["evaluation_20_episodes_seconds"]) == {"1", "10"}
    table = capsys.readouterr().out.split("\n\n")[-1].strip().splitlines()
    assert table[0] == "| steps/s | bc | iql |" and len(table) == 4
    rates = {(r["algo"], r["load"]): r["steps_per_second"] for r in written["updates"]}
    assert table[2] == f"| 2x32, 1 thread, idle | {rates['bc', 0]:.0f} | {rates['iql', 0]:.0f} |"
    assert table[3].startswith("| 2x32, 1 thread, 1 busy core | ")


def test_the_table_leaves_a_cell_empty_where_a_setting_was_not_measured():
    rows = [{"algo": "bc", "hidden": 128, "threads": 2, "load": 2, "steps_per_second": 183.4},
            {"algo": "iql", "hidden": 128, "threads": 1, "load": 0, "steps_per_second": 361.2}]
    assert bench.markdown_table(rows).splitlines()[2:] == ["| 2x128, 1 thread, idle |  | 361 |",
                                                           "| 2x128, 2 threads, 2 busy cores | 183 |  |"]


def test_the_corl_shaped_yardstick_is_an_iql_update_that_learns():
    """The yardstick times real work: its three losses, every network changed, its value loss falling."""
    data = make_transitions([-1.0] * 512, ends=[127, 255, 383, 511], obs_dim=4)  # the maze's -1 a step
    yardstick = tool("iql_versus_corl").CorlShapedIQL(data, hidden=32)
    before = [p.detach().clone() for net in (yardstick.q1, yardstick.v, yardstick.mean, yardstick.q1_target)
              for p in net.parameters()]
    losses = [yardstick.update(yardstick.sample()) for _ in range(300)]
    assert set(losses[0]) == {"value_loss", "q_loss", "actor_loss"}
    after = [p for net in (yardstick.q1, yardstick.v, yardstick.mean, yardstick.q1_target) for p in net.parameters()]
    assert all(not torch.equal(b, a) for b, a in zip(before, after))
    first, last = (sum(step["q_loss"] for step in losses[i:i + 50]) / 50 for i in (0, 250))
    assert last < first


def test_the_comparison_with_corl_writes_both_rates_and_their_ratio(tmp_path, capsys):
    out = tmp_path / "versus.json"
    assert tool("iql_versus_corl").main(["--hidden", "32", "--steps", "5", "--rounds", "2", "--out", str(out)]) == 0
    versus = json.loads(out.read_text())["32"]
    assert versus["kit"] > 0 and versus["corl_shaped"] > 0
    kit, corl = versus["kit"], versus["corl_shaped"]  # each rounded to 0.1; the ratio, of the exact rates, to 0.01
    assert (kit - 0.05) / (corl + 0.05) - 0.005 <= versus["ratio"] <= (kit + 0.05) / (corl - 0.05) + 0.005, versus
    assert f"{versus['ratio']:.2f}x" in capsys.readouterr().out
