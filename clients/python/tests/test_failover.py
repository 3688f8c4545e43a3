"""Several server addresses: the client's channel uses one at a time, and when that server
dies the worker moves to the next address and resumes its session there. The next address is
a standby server started on the same database after the first one was killed."""

from __future__ import annotations

from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import pytest

from apprentice_client import Client, LocalServer, Worker
from apprentice_client.client import _target
from conftest import ADMIN_TOKEN, TOKENS, WORKER_TOKEN, cartpole_expert


class KillFirstStartStandby(gym.Wrapper[Any, Any, Any, Any]):
    """SIGKILLs the first server at a global step, then starts the standby."""

    def __init__(self, env: gym.Env[Any, Any], first: LocalServer, standby: LocalServer, at_step: int) -> None:
        super().__init__(env)
        self.first, self.standby, self.at_step = first, standby, at_step
        self.steps = 0

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        self.steps += 1
        if self.steps == self.at_step:
            self.first.kill()
            self.standby.start()
        return self.env.step(action)


def test_a_worker_fails_over_to_the_next_address_and_loses_no_step(binary: Path, tmp_path: Path) -> None:
    first = LocalServer(binary, tokens=TOKENS, data_dir=tmp_path / "data").start()
    standby = LocalServer(binary, tokens=TOKENS, data_dir=tmp_path / "data")
    try:
        run = Client(first.grpc_address, token=ADMIN_TOKEN).create_run(
            {
                "name": "failover",
                "observation_dim": 4,
                "action_space": {"discrete": {"n": 2}},
                "algorithm": "dagger",
                "beta": {"kind": "constant", "beta": 0.5},
                "quota": {"episodes": 2},
                "iterations": 2,
                "seed": 4,
            }
        )
        env = KillFirstStartStandby(gym.make("CartPole-v1"), first, standby, at_step=60)
        replicas = Client(f"{first.grpc_address},{standby.grpc_address}", token=WORKER_TOKEN)
        assert replicas.address == f"ipv4:{first.grpc_address},{standby.grpc_address}"
        stats = Worker(replicas, run.id, env, cartpole_expert, batch_steps=16).run()
        assert stats.completed
        assert stats.reconnects >= 1, stats
        finished = Client(standby.grpc_address, token=ADMIN_TOKEN).get_run(run.id)
        assert [s.iteration for s in finished.iterations] == [1, 2]
        # Every acked step is stored, none twice.
        assert finished.steps == stats.steps, (finished.steps, stats.steps, stats.resent_batches)
    finally:
        first.kill()
        assert standby.stop() == 0, standby.log_tail()


def test_address_lists_become_grpc_targets() -> None:
    assert _target("127.0.0.1:50051") == "127.0.0.1:50051"
    assert _target("http://127.0.0.1:50051/") == "127.0.0.1:50051"
    assert _target("http://10.0.0.5:50051, 10.0.0.6:50051") == "ipv4:10.0.0.5:50051,10.0.0.6:50051"
    assert _target(["localhost:1", "127.0.0.1:2"]) == "ipv4:127.0.0.1:1,127.0.0.1:2"
    assert _target("[::1]:1,[::1]:2") == "ipv6:[::1]:1,[::1]:2"
    assert _target("dns:///apprentice.svc:50051") == "dns:///apprentice.svc:50051"
    with pytest.raises(ValueError, match="empty address"):
        _target("127.0.0.1:1,,127.0.0.1:2")
    with pytest.raises(ValueError, match="not host:port"):
        _target("127.0.0.1,127.0.0.1:2")
    with pytest.raises(ValueError, match="mixes IPv6"):
        _target("127.0.0.1:1,[::1]:2")
