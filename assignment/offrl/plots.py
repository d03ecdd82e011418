"""Figures: learning curves (the mean over seeds with a min-max band) and policy rollouts drawn in the maze."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

if "ipykernel" not in sys.modules:  # scripts and workers draw into files; a notebook keeps its inline figures
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {"bc": "tab:gray", "filtered_bc": "tab:orange", "awr": "tab:blue", "iql": "tab:green", "awac": "tab:purple",
          "cql": "tab:red", "actor_critic": "tab:brown", "rcbc": "tab:pink", "bcq": "tab:olive",
          "mopo": "tab:cyan", "combo": "darkred"}
MARKERS = {"bc": "^", "filtered_bc": "D", "awr": "s", "iql": "o", "awac": "v", "cql": "P", "actor_critic": "X",
           "rcbc": "*", "bcq": "h", "mopo": "<", "combo": ">"}  # overlapping curves stay visible
LABELS = {"bc": "BC", "filtered_bc": "filtered BC (top 10%)", "awr": "AWR (Monte Carlo)", "iql": "IQL",
          "awac": "AWAC", "cql": "CQL", "actor_critic": "actor-critic (no constraint)",
          "rcbc": "return-conditioned BC", "bcq": "BCQ", "mopo": "MOPO (model, reward penalty)",
          "combo": "COMBO (model, CQL penalty)"}


def cell_xy(maze_map, row: int, col: int) -> tuple[float, float]:
    """Centre of a cell in the env's coordinates (gymnasium-robotics' Maze.cell_rowcol_to_xy, scaling 1)."""
    height, width = len(maze_map), len(maze_map[0])
    return col + 0.5 - width / 2, height / 2 - (row + 0.5)


def draw_maze(ax, maze_map, start_cell=None, goal_cell=None):
    for r, row in enumerate(maze_map):
        for c, value in enumerate(row):
            if value == 1:
                x, y = cell_xy(maze_map, r, c)
                ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, color="0.25"))
    if start_cell is not None:
        ax.plot(*cell_xy(maze_map, *start_cell), "s", ms=11, mfc="none", mec="tab:blue", mew=2, label="start")
    if goal_cell is not None:
        ax.add_patch(plt.Circle(cell_xy(maze_map, *goal_cell), 0.45, color="tab:red", alpha=0.3, label="goal"))
    height, width = len(maze_map), len(maze_map[0])
    ax.set_xlim(-width / 2, width / 2)
    ax.set_ylim(-height / 2, height / 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_cell_values(ax, maze_map, cells, values, norm, cmap: str = "viridis", label: str = ""):
    """The maze with each free cell of `cells` filled by the colour of its value (`norm` maps values to [0, 1]),
    and a colour bar labelled `label`."""
    draw_maze(ax, maze_map)
    colormap = plt.get_cmap(cmap)
    for cell, value in zip(cells, values):
        x, y = cell_xy(maze_map, *cell)
        ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, color=colormap(norm(value))))
    ax.figure.colorbar(plt.cm.ScalarMappable(norm, colormap), ax=ax, label=label, shrink=0.85)


def curve_style(name: str, index: int) -> dict:
    """A method's colour and marker; "reference <algo>" keeps the algo's colour, "yours: <algo>" is black."""
    if name.startswith("yours"):
        return dict(color="k", marker="*", ms=11, lw=2.5)
    algo = name.split()[-1]
    return dict(color=COLORS.get(algo, f"C{index}"), marker=MARKERS.get(algo, "o"), ms=max(3.0, 9 - 1.5 * index), lw=2)


def plot_learning_curves(curves: dict[str, list[dict]], path: Path, best_trajectory: float | None = None,
                         title: str = "", stitching: bool = True, maze: bool = True) -> None:
    """curves: algo -> list over seeds of {"step": [...], "normalized_score": [...], "success_rate": [...]}.

    Left: normalized score, the mean over seeds and a band from the lowest to the highest seed (so the band
    never shows a value no run had); right: success rate, the same way. Not `maze` (a locomotion task, which
    has no goal): the right panel is the episode return, and 100 the best policy of the data's online agent.
    """
    fig, (ax, ax_success) = plt.subplots(1, 2, figsize=(12, 4.4), gridspec_kw={"width_ratios": [3, 2]})
    for i, (algo, runs) in enumerate(curves.items()):
        steps = np.asarray(runs[0]["step"])
        label = f"{LABELS.get(algo, algo)} ({len(runs)} seed{'s' if len(runs) > 1 else ''})"
        style = curve_style(algo, i)
        for axis, key in ((ax, "normalized_score"), (ax_success, "success_rate" if maze else "return")):
            values = np.asarray([r[key] for r in runs], dtype=float) * (100 if key == "success_rate" else 1)
            mean, low, high = values.mean(0), values.min(0), values.max(0)  # the band: the runs' own range
            axis.plot(steps, mean, label=label, **style)
            axis.fill_between(steps, low, high, color=style["color"], alpha=0.2)
    best = "controller driving the whole route" if maze else "best policy of the data's online agent"
    ax.axhline(100, color="k", ls=":", lw=1, label=f"{best} (= 100)")
    if best_trajectory is not None:
        ax.axhline(best_trajectory, color="tab:red", ls="--", lw=1.5,
                   label="best dataset trajectory from the start" + (" (none reaches the goal)" if stitching else ""))
    ax.set_xlabel("gradient steps")
    ax.set_ylabel(f"normalized score (0 = random, 100 = {'controller' if maze else 'best policy'})")
    ax.set_title(title or "Offline RL on the stitching maze: does the method beat the data?", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    ax_success.set_xlabel("gradient steps")
    if maze:
        ax_success.set_ylabel("episodes reaching the goal (%)")
        ax_success.set_ylim(-5, 105)
        ax_success.set_title("Success rate from the task's start", fontsize=10)
    else:
        ax_success.set_ylabel("episode return")
        ax_success.set_title("Return of the deterministic policy", fontsize=10)
    for axis in (ax, ax_success):
        axis.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_rollouts(paths_by_algo: dict[str, list[np.ndarray]], maze_map, start_cell, goal_cell, path: Path,
                  success_by_algo: dict[str, float] | None = None) -> None:
    """One panel per method: the final policy's evaluation episodes as lines through the maze."""
    n = len(paths_by_algo)
    fig, axes = plt.subplots(1, n, figsize=(3.3 * n, 3.6), squeeze=False)
    for ax, (algo, paths) in zip(axes[0], paths_by_algo.items()):
        draw_maze(ax, maze_map, start_cell, goal_cell)
        for p in paths:
            ax.plot(p[:, 0], p[:, 1], color=COLORS.get(algo, "k"), alpha=0.5, lw=1)
            ax.plot(p[-1, 0], p[-1, 1], ".", color="k", ms=4)
        rate = "" if success_by_algo is None else f": {100 * success_by_algo[algo]:.0f}% reach the goal"
        ax.set_title(f"{LABELS.get(algo, algo)}{rate}", fontsize=9)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8)
    fig.suptitle("Final policies from the start cell (deterministic actions, one line per evaluation episode)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def draw_finetune_panel(ax, curves: dict[str, dict[str, list[dict]]], key: str) -> None:
    """One panel of `key` against environment steps: per method its fine-tuned runs (solid) and runs from
    scratch (dotted), mean over seeds with a min-max band, and its offline runs' final value (dashed line at
    0 env steps and on: where the agent would stay without the environment)."""
    scale = 100 if key == "success_rate" else 1
    for i, (algo, starts) in enumerate(curves.items()):
        style = curve_style(algo, i)
        for start, ls in (("finetune", "-"), ("scratch", ":")):
            if start not in starts:
                continue
            runs = starts[start]
            steps = np.asarray(runs[0]["env_step"])
            values = np.asarray([r[key] for r in runs], dtype=float) * scale
            ax.plot(steps, values.mean(0), ls=ls, color=style["color"], marker=style["marker"], ms=4, lw=2,
                    label=f"{LABELS.get(algo, algo)} {'fine-tuned' if start == 'finetune' else 'from scratch'}"
                          f" ({len(runs)} seed{'s' * (len(runs) > 1)})")
            ax.fill_between(steps, values.min(0), values.max(0), color=style["color"], alpha=0.15)
        if "offline" in starts and key in starts["offline"][0]:
            final = np.mean([r[key][-1] for r in starts["offline"]]) * scale
            ax.axhline(final, color=style["color"], ls="--", lw=1.2, label=f"{LABELS.get(algo, algo)} offline only")
    ax.set_xlabel("environment steps online")
    ax.set_ylabel("episodes reaching the goal (%)" if key == "success_rate" else
                  "normalized score (0 = random, 100 = controller)")
    if key == "success_rate":
        ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)


def plot_finetune_curves(results: dict[str, dict], path: Path) -> None:
    """`offrl.finetune_demo`'s results: one row per dataset, success rate and normalized score against
    environment steps."""
    fig, axes = plt.subplots(len(results), 2, figsize=(12, 4.2 * len(results)), squeeze=False)
    for row, (dataset, result) in zip(axes, results.items()):
        for ax, key in zip(row, ("success_rate", "normalized_score")):
            draw_finetune_panel(ax, result["curves"], key)
            ax.set_title(f"{Path(dataset).name}: {'success from the start' if key == 'success_rate' else 'score'}",
                         fontsize=10)
        row[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
