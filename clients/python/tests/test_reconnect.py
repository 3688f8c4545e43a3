"""The worker survives a server crash mid-episode: it resumes its session, resends what was
not committed, and the server ends up with every step exactly once."""

from __future__ import annotations

from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym

from apprentice_client import Client, LocalServer, Worker
from conftest import ADMIN_TOKEN, TOKENS, WORKER_TOKEN, cartpole_expert


class CrashingServerDuringStep(gym.Wrapper[Any, Any, Any, Any]):
    """Kills the server (SIGKILL) and starts it again at the given global steps."""

    def __init__(self, env: gym.Env[Any, Any], server: LocalServer, at_steps: set[int]) -> None:
        super().__init__(env)
        self.server = server
        self.at_steps = at_steps
        self.steps = 0
        self.crashes = 0

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        self.steps += 1
        if self.steps in self.at_steps:
            self.server.kill()
            self.server.start()
            self.crashes += 1
        return self.env.step(action)


def test_a_killed_server_loses_no_step_and_stores_none_twice(binary: Path, tmp_path: Path) -> None:
    server = LocalServer(binary, tokens=TOKENS, data_dir=tmp_path / "data").start()
    try:
        admin = Client(server.grpc_address, token=ADMIN_TOKEN)
        run = admin.create_run(
            {
                "name": "crash",
                "observation_dim": 4,
                "action_space": {"discrete": {"n": 2}},
                "algorithm": "dagger",
                "beta": {"kind": "constant", "beta": 0.5},
                "quota": {"episodes": 2},
                "iterations": 2,
                "seed": 9,
            }
        )
        # Mid-episode crashes in both iterations, with batches of 16 steps in flight.
        env = CrashingServerDuringStep(gym.make("CartPole-v1"), server, {37, 150})
        worker = Worker(Client(server.grpc_address, token=WORKER_TOKEN), run.id, env, cartpole_expert, batch_steps=16)
        stats = worker.run()
        assert env.crashes == 2
        assert stats.completed
        assert stats.reconnects >= 2, stats
        print(f"reconnects {stats.reconnects}, resent batches {stats.resent_batches}, steps {stats.steps}")
        finished = admin.get_run(run.id)
        assert finished.steps == stats.steps, (finished.steps, stats.steps, stats.resent_batches)
        assert finished.labeled_steps == stats.steps
        assert [s.iteration for s in finished.iterations] == [1, 2]
    finally:
        assert server.stop() == 0, server.log_tail()
