"""The asyncio client against a real server: a run created, steps streamed and acked, the new
version watched, remote actions that agree with local inference, an evaluation reported, and
errors raised as the blocking client raises them."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import numpy as np
import pytest

from apprentice_client import AsyncClient, LocalServer, NotFound
from apprentice_client import types as pb
from apprentice_client._proto import rollouts_pb2
from conftest import ADMIN_TOKEN, cartpole_expert


def _steps(n: int, seed: int) -> list[rollouts_pb2.Step]:
    rng = np.random.default_rng(seed)
    steps = []
    for t in range(n):
        obs = rng.uniform(-0.2, 0.2, 4).astype(np.float32)
        label = pb.Action(index=cartpole_expert(obs))
        steps.append(
            rollouts_pb2.Step(
                episode=1,
                t=t,
                observation=obs.tolist(),
                executed_action=label,
                expert_label=label,
                reward=1.0,
                done=t == n - 1,
                policy_version=1,
                beta=1.0,
                expert_executed=True,
            )
        )
    return steps


def test_the_async_client_runs_an_iteration_end_to_end(server: LocalServer) -> None:
    async def main() -> None:
        async with AsyncClient(server.grpc_address, token=ADMIN_TOKEN) as client:
            await client.wait_ready()
            run = await client.create_run(
                {
                    "name": "python-aio",
                    "observation_dim": 4,
                    "action_space": {"discrete": {"n": 2}},
                    "algorithm": "dagger",
                    "quota": {"steps": 200},
                    "iterations": 1,
                    "evaluation_episodes": 2,
                }
            )
            assert (await client.get_run(run.id)).id == run.id
            assert run.id in [r.id for r in await client.list_runs()]
            session = await client.open_session(run.id, worker="aio")

            async def batches() -> AsyncIterator[rollouts_pb2.StepBatch]:
                yield rollouts_pb2.StepBatch(session_id=session.session_id, sequence=1, steps=_steps(200, 1))

            acks = [ack async for ack in client.stream_steps(batches())]
            assert [(a.sequence, a.committed_steps) for a in acks] == [(1, 200)]

            updates = [u async for u in client.watch_policy(run.id, after_version=1, timeout=60)]
            assert [u.version for u in updates] == [2]
            assert updates[0].completed
            local = updates[0].policy
            assert local is not None and local.version == 2
            probes = np.random.default_rng(2).uniform(-0.2, 0.2, (16, 4)).astype(np.float32)
            remote = await client.act(run.id, probes)
            assert remote.tolist() == local.act_batch(probes).tolist()
            agree = sum(int(a == cartpole_expert(p)) for a, p in zip(remote.tolist(), probes, strict=True))
            assert agree >= 12, "the fit on 200 labels mostly copies the expert"

            report = await client.report_evaluation(
                session.session_id,
                2,
                [{"seed": 1, "total_return": 4.0, "steps": 4}, {"seed": 2, "total_return": 6.0, "steps": 6}],
            )
            assert (report.stored, report.best_version) == (2, 2)
            assert report.evaluation.mean_return == pytest.approx(5.0)

            # Calls run concurrently on one channel.
            fetched = await asyncio.gather(*(client.get_policy(run.id, version=v) for v in (1, 2)))
            assert [p.version for p in fetched] == [1, 2]

            with pytest.raises(NotFound) as missing:
                await client.get_run("run-that-does-not-exist")
            assert missing.value.field == "run_id"

    asyncio.run(main())
