"""A run's lifecycle from Python: a cancelled run's workers return from ``Worker.run()``
(told in their acks while they collect, or by the end of ``WatchPolicy`` while they wait), its
data stays; archived runs leave ``list_runs``; a deleted run is gone; the last worker seen; the
asyncio client's calls alike."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any, SupportsFloat

import gymnasium as gym
import pytest

from apprentice_client import AsyncClient, Client, FailedPrecondition, LocalServer, NotFound, Worker
from apprentice_client import types as pb
from conftest import ADMIN_TOKEN, cartpole_expert

CARTPOLE = {
    "observation_dim": 4,
    "action_space": {"discrete": {"n": 2}},
    "algorithm": "dagger",
    "quota": {"steps": 400},
    "iterations": 50,
}


class CancelsAtStep(gym.Wrapper[Any, Any, Any, Any]):
    """Cancels the run (as an admin elsewhere would) at the given step."""

    def __init__(self, env: gym.Env[Any, Any], admin: Client, run_id: str, at_step: int) -> None:
        super().__init__(env)
        self.admin, self.run_id, self.at_step, self.steps = admin, run_id, at_step, 0

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        self.steps += 1
        if self.steps == self.at_step:
            assert self.admin.cancel_run(self.run_id).status == pb.RUN_STATUS_CANCELLED
        return self.env.step(action)


def test_a_worker_returns_once_its_run_is_cancelled_and_the_data_stays(admin: Client, worker_client: Client) -> None:
    run = admin.create_run({"name": "python-cancel", **CARTPOLE})
    env = CancelsAtStep(gym.make("CartPole-v1"), admin, run.id, at_step=30)
    stats = Worker(worker_client, run.id, env, cartpole_expert, batch_steps=8).run()
    assert stats.cancelled and not stats.completed
    after = admin.get_run(run.id)
    assert after.status == pb.RUN_STATUS_CANCELLED
    assert after.steps == stats.steps >= 30
    assert after.last_worker_seen_ms > 0
    # Again: answered as it is. A worker started on it now returns at once.
    assert admin.cancel_run(run.id).status == pb.RUN_STATUS_CANCELLED
    assert Worker(worker_client, run.id, gym.make("CartPole-v1"), cartpole_expert).run().cancelled


def test_a_worker_waiting_for_the_next_version_returns_when_the_run_is_cancelled(
    admin: Client, worker_client: Client
) -> None:
    # People label this run: once its steps are collected the worker waits on WatchPolicy.
    run = admin.create_run(
        {
            "name": "python-cancel-waiting",
            **CARTPOLE,
            "quota": {"steps": 20},
            "beta": {"kind": "constant", "beta": 0.0},
            "labeling": {"expert": "human"},
        }
    )
    worker = Worker(worker_client, run.id, gym.make("CartPole-v1"), None, batch_steps=10)
    result: list[Any] = []
    thread = threading.Thread(target=lambda: result.append(worker.run()))
    thread.start()
    deadline = time.monotonic() + 20
    while admin.get_run(run.id).steps < 20 and time.monotonic() < deadline:
        time.sleep(0.05)
    admin.cancel_run(run.id)
    thread.join(timeout=20)
    assert not thread.is_alive(), "Worker.run() returned"
    assert result[0].cancelled and not result[0].completed


def test_archived_runs_leave_the_list_and_deleted_runs_are_gone(admin: Client) -> None:
    run = admin.create_run({"name": "python-archive", **CARTPOLE})
    assert admin.archive_run(run.id).archived
    assert run.id not in [r.id for r in admin.list_runs()]
    assert run.id in [r.id for r in admin.list_runs(include_archived=True)]
    assert not admin.archive_run(run.id, archived=False).archived
    assert run.id in [r.id for r in admin.list_runs()]
    with pytest.raises(FailedPrecondition, match="force"):
        admin.delete_run(run.id)
    assert admin.delete_run(run.id, force=True) == 0
    with pytest.raises(NotFound, match="run_id"):
        admin.get_run(run.id)
    with pytest.raises(NotFound, match="run_id"):
        admin.cancel_run(run.id)


def test_the_async_client_cancels_archives_and_deletes(server: LocalServer) -> None:
    async def main() -> None:
        async with AsyncClient(server.grpc_address, token=ADMIN_TOKEN) as client:
            run = await client.create_run({"name": "python-aio-lifecycle", **CARTPOLE})
            assert (await client.cancel_run(run.id)).status == pb.RUN_STATUS_CANCELLED
            assert (await client.archive_run(run.id)).archived
            assert run.id not in [r.id for r in await client.list_runs()]
            assert run.id in [r.id for r in await client.list_runs(include_archived=True)]
            assert await client.delete_run(run.id) == 0
            with pytest.raises(NotFound):
                await client.get_run(run.id)

    asyncio.run(main())
