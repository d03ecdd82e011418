"""Plot one of your runs against the reference curves (the mean over 3 seeds of every baseline, with its min-max band).

    python -m offrl.compare results/runs/pointmaze-medium-stitch-v0/iql/seed0

Writes comparison.png into the run's folder. The reference curves are `notebooks/reference_curves.json`,
written by `make reference-curves` from the reference files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from offrl.data import reference_curves_path
from offrl.demo import read_curve
from offrl.plots import LABELS, plot_learning_curves


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder written by offrl.train (holds progress.csv)")
    parser.add_argument("--reference", type=Path, default=None)
    args = parser.parse_args(argv)
    reference = args.reference or reference_curves_path()
    if not (args.run / "progress.csv").is_file():
        parser.exit(2, f"error: {args.run} holds no progress.csv: pass a folder written by offrl.train\n")
    if not reference.is_file():
        parser.exit(2, f"error: no reference curves at {reference}\n")
    ref = json.loads(reference.read_text())
    config = json.loads((args.run / "config.json").read_text())
    curves = {f"reference {algo}": runs for algo, runs in ref["curves"].items()}
    mine = f"yours: {config['algo']}"
    curves[mine] = [read_curve(args.run)]
    name = LABELS.get(config["algo"], config["algo"])
    LABELS.update({f"reference {a}": f"reference {LABELS.get(a, a)}" for a in ref["curves"]})
    LABELS[mine] = f"your {name}"
    out = args.run / "comparison.png"
    plot_learning_curves(curves, out, title=f"Your {name} against the reference baselines")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
