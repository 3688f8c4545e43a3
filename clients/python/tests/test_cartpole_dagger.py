"""DAgger on CartPole-v1 through the Python worker: the learner, evaluated locally with numpy
on seeded episodes, balances the pole like the expert (examples/cartpole_dagger.py)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from apprentice_client import Client, LocalServer
from conftest import ADMIN_TOKEN

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "cartpole_dagger.py"


@pytest.fixture(scope="module")
def example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("cartpole_dagger", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_the_expert_balances_the_pole(example: ModuleType) -> None:
    assert example.evaluate(example.expert, episodes=20, seed=0) == [500.0] * 20


def test_dagger_through_the_python_worker_learns_to_balance(
    example: ModuleType, admin: Client, worker_client: Client
) -> None:
    result = example.run_dagger(admin, worker_client, iterations=6, episodes_per_iteration=2, evaluation_episodes=10)
    run = admin.get_run(result.run_id)
    assert run.status == 3, "RUN_STATUS_COMPLETED"
    assert [r.iteration for r in result.iterations] == [1, 2, 3, 4, 5, 6]
    # beta_1 = 1 (the expert drives), then 0 (the learner drives, the expert labels).
    assert [r.beta for r in result.iterations] == [1.0] + [0.0] * 5
    # D aggregates every labeled step of every iteration.
    total = 0
    for r in result.iterations:
        total += r.labeled_steps
        assert r.dataset_size == total
    returns = [r.learner_return for r in result.iterations]
    # Behaviour cloning alone (version 2, fit on the expert's own states) falls early ...
    assert returns[0] < 300, returns
    # ... the learner trained on its own states, labeled by the expert, balances the pole.
    assert result.final_return >= 400, returns
    assert max(returns) == 500.0, returns


def test_the_example_runs_from_the_command_line(server: LocalServer) -> None:
    env = {**os.environ, "APPRENTICE_ADDRESS": server.grpc_address, "APPRENTICE_TOKEN": ADMIN_TOKEN}
    done = subprocess.run(
        [sys.executable, str(EXAMPLE), "--iterations", "4", "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["expert_return"] == 500.0
    assert [r["iteration"] for r in result["iterations"]] == [1, 2, 3, 4]
    assert result["iterations"][-1]["learner_return"] >= 400, result
