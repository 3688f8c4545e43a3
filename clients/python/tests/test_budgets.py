"""Exact budgets through the Python client: the server cuts every iteration at its quota and
the worker, told what the iteration still wants, sends no more (a quota of 300 labeled steps
and batches of 256: 256, then 44); :func:`compare` runs BC and DAgger on the same simulator
and expert with the same budget and returns their curves side by side."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from apprentice_client import Client, compare
from conftest import cartpole_expert

SPEC: dict[str, Any] = {
    "observation_dim": 4,
    "action_space": {"discrete": {"n": 2}},
    "beta": {"kind": "first_then_zero"},
    "learner": {"kind": "logistic", "l2": 0.001},
    "feature_map": {"kind": "identity"},
}


def test_bc_and_dagger_get_the_same_labels_each_iteration(admin: Client, worker_client: Client) -> None:
    comparison = compare(
        admin,
        {
            "bc": {**SPEC, "name": "budget-bc", "algorithm": "bc"},
            "dagger": {**SPEC, "name": "budget-dagger", "algorithm": "dagger"},
        },
        lambda: gym.make("CartPole-v1"),
        cartpole_expert,
        quota={"steps": 300},
        iterations=3,
        seed=3,
        evaluation_episodes=2,
        worker_client=worker_client,
    )
    assert [(c.name, c.algorithm) for c in comparison.curves] == [("bc", "bc"), ("dagger", "dagger")]
    for curve in comparison.curves:
        assert [p.labeled_steps for p in curve.points] == [300, 300, 300], curve
        assert [p.labels for p in curve.points] == [300, 600, 900], curve
        assert all(p.mean_return is not None and p.best_return is not None for p in curve.points), curve
        best = [p.best_return or 0.0 for p in curve.points]
        assert best == sorted(best), "the best return so far never goes down"
        for p in curve.points:
            assert p.low is not None and p.high is not None, p
            assert p.low <= (p.mean_return or 0.0) <= p.high, p
        run = admin.get_run(curve.run_id)
        # Nothing rolled out past the quota: the worker sent exactly what was wanted.
        assert [s.surplus_steps for s in run.iterations] == [0, 0, 0]
        assert curve.stats is not None and curve.stats.steps == 900
    rows = comparison.side_by_side()
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert rows[-1]["bc_labels"] == rows[-1]["dagger_labels"] == 900
    assert len(comparison.rows()) == 6
    assert "dagger_best_return" in comparison.table().splitlines()[0]
    assert "dagger_best_low" in comparison.table().splitlines()[0]
