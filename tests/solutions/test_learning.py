"""A short seeded learning check of the reference IQL on the embedded stitching dataset.

The full claim (IQL beats BC, filtered BC and the data's best trajectory on every seed) is checked
outside the test suite by `make reference-curves` (seeds 0, 1 and 2); here one seed must learn to reach
the goal. 12,500 of the handout's 15,000 steps: seed 0 reaches it from step 10,500 on (success 1.0 at every
evaluation from there to 15,000, evaluated every 500 steps; reference_curves.json: 1.0 at 12,500 too).
"""

import pytest

from offrl.train import train

pytestmark = pytest.mark.slow


def test_reference_iql_learns_to_stitch_on_the_embedded_maze(tmp_path):
    final = train("iql", impl="solutions", steps=12_500, eval_every=12_500, eval_episodes=10, seed=0,
                  out=tmp_path, progress=False)
    assert final["success_rate"] >= 0.8, final
    assert final["normalized_score"] > 60, final
