"""`make bench` on a tiny budget: the throughput benchmark's JSON and table, the comparison with a CORL-shaped
update, and docs/benchmarks.md rendered from what the steps write."""

import json

import pytest
import torch

from autograder import bench as grading_bench
from offrl import bench
from support import make_transitions
from support.commands import tool

pytestmark = pytest.mark.slow


def test_the_benchmark_writes_every_setting_and_prints_the_readme_table(tmp_path, capsys):
    out = tmp_path / "bench.json"
    argv = ["--steps", "5", "--threads", "1", "--hidden", "32", "--load", "0", "1", "--algos", "bc", "iql",
            "--workers", "2", "--worker-seconds", "0.2", "--out", str(out)]
    assert bench.main(argv) == 0
    written = json.loads(out.read_text())
    assert written["command"] == "python -m offrl.bench " + " ".join(argv)
    assert set(written["machine"]) == {"date", "cpu", "cpu_threads", "torch", "load_average"}
    assert written["iql_workers"]["hidden"] == 32 and written["iql_workers"]["steps_per_second"]["2"] > 0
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


MACHINE = {"date": "2026-01-02 03:04 UTC", "cpu": "Some CPU (avx2)", "cpu_threads": 2, "torch": "2.13.0",
           "load_average": 0.5}


def test_the_page_stamps_each_section_and_names_the_command_of_what_was_not_measured(tmp_path, monkeypatch):
    rows = [{"algo": "iql", "hidden": 128, "threads": 1, "load": 0, "steps_per_second": 250.4}]
    throughput = {"updates": rows, "iql_matmul_floor": {"128": {"gflops": 150.0, "step_mflop": 140.7,
                                                                "steps_per_second": 1066.1}},
                  "evaluation_20_episodes_seconds": {"1": 0.5, "10": 0.26},
                  "iql_workers": {"hidden": 128, "steps_per_second": {"1": 240.0, "2": 380.0}},
                  "machine": MACHINE, "command": "python -m offrl.bench --hidden 128"}
    grading = {"machine": MACHINE, "command": "python -m autograder.bench --time 'make demo'",
               "gradings": [{"submission": "solutions", "score": 118.0, "max_score": 118.0,
                             "wall_seconds": 9.4, "part_seconds": {"1a": 0.02, "1b": 0.02, "1c": 0.02, "4a": 1.4}}],
               "commands": [{"command": "make demo", "wall_seconds": 72.0, "exit_status": 0}]}
    monkeypatch.chdir(tmp_path)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "bench.json").write_text(json.dumps(throughput))
    (tmp_path / "results" / "grading_bench.json").write_text(json.dumps(grading))
    assert grading_bench.main(["--page", "docs/benchmarks.md", "--page-only"]) == 0
    page = (tmp_path / "docs" / "benchmarks.md").read_text()
    assert page.startswith("# Benchmarks\n") and "Generated by `make bench`" in page
    stamp = "(2026-01-02 03:04 UTC, Some CPU (avx2), 2 CPU threads, torch 2.13.0, load average 0.5 before it):"
    assert f"Measured by `python -m offrl.bench --hidden 128` {stamp}" in page
    assert bench.markdown_table(rows) in page
    assert "at most 1066 steps/s; IQL reached 23% of it" in page
    assert "0.26 s on 10 envs, 0.50 s on 1 env" in page and "| 2 | 380 |" in page
    assert "Not in this run: the comparison (`python tools/iql_versus_corl.py` measures it)." in page
    assert "| the reference (its files and the source notebooks) | 118 of 118 | 9.4 |" in page
    assert "| 1a-1c | 0.02 |\n| 4a | 1.40 |" in page
    assert "Not in this run: a class (`python -m autograder.bench --batch 20` measures it)." in page
    assert "| `make demo` | 72.0 | 0 |" in page


def test_a_timed_command_records_its_wall_time_and_exit_status():
    timed = grading_bench.time_command("exit 3")
    assert timed["command"] == "exit 3" and timed["exit_status"] == 3 and timed["wall_seconds"] >= 0
