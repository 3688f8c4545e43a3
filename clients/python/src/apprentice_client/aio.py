"""The asyncio client: :class:`AsyncClient` is :class:`~apprentice_client.Client` over
``grpc.aio``, each call a coroutine (and each stream an async iterator), for programs that run
an event loop::

    import asyncio
    from apprentice_client.aio import AsyncClient

    async def main() -> None:
        async with AsyncClient("127.0.0.1:50051", token="...") as client:
            run = await client.create_run({...})
            async for update in client.watch_policy(run.id):
                print(update.version, update.best_version)
            actions = await client.act(run.id, observations)

    asyncio.run(main())

The calls, their arguments and what they return are those of the blocking client; failures
raise the same :class:`~apprentice_client.errors.ApprenticeError` subclasses. A client belongs
to the event loop it was created in (``grpc.aio``'s rule): create it inside a coroutine.
"""

from __future__ import annotations

import os
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import grpc
import grpc.aio
import numpy as np

from ._proto import (
    policies_pb2,
    policies_pb2_grpc,
    rewards_pb2,
    rewards_pb2_grpc,
    rollouts_pb2,
    rollouts_pb2_grpc,
    runs_pb2,
    runs_pb2_grpc,
)
from ._proto import types_pb2 as pb
from .client import (
    RESET_DISTRIBUTIONS,
    ActionLike,
    EvaluationEpisode,
    Observations,
    PolicyUpdate,
    Transition,
    _act_request,
    _actions_array,
    _channel_options,
    _credentials,
    _episode_proto,
    _observations_flat,
    _onnx_request,
    _target,
    _write_whole,
    dataset_chunks,
    to_action,
)
from .errors import ApprenticeError, from_rpc_error
from .policy import LocalPolicy
from .spec import run_spec

__all__ = ["AsyncClient"]

_Response = TypeVar("_Response")


class AsyncClient:
    """A connection to an apprentice server's gRPC API for asyncio programs.

    Args:
        address: ``host:port`` of the gRPC API (``http://host:port`` is accepted too), or
            several replicas' (a comma list or a sequence; see ``Client``).
        token: a bearer token of the admin, worker or labeler role, or ``None``.
        credentials: ``grpc.ChannelCredentials`` for TLS; plaintext when ``None`` and the
            address is not ``https://``.
        ca_file, client_cert, client_key: PEM files for TLS, as ``Client`` takes them.
        timeout: default deadline in seconds of unary calls (``None``: no deadline).
    """

    def __init__(
        self,
        address: str | Sequence[str],
        token: str | None = None,
        *,
        credentials: grpc.ChannelCredentials | None = None,
        ca_file: str | os.PathLike[str] | None = None,
        client_cert: str | os.PathLike[str] | None = None,
        client_key: str | os.PathLike[str] | None = None,
        timeout: float | None = 60.0,
    ) -> None:
        credentials = _credentials(address, credentials, ca_file, client_cert, client_key)
        self.address = _target(address)
        self.token = token
        self.timeout = timeout
        if credentials is None:
            self.channel = grpc.aio.insecure_channel(self.address, options=_channel_options(self.address))
        else:
            self.channel = grpc.aio.secure_channel(self.address, credentials, options=_channel_options(self.address))
        self.runs = runs_pb2_grpc.RunsStub(self.channel)
        self.rollouts = rollouts_pb2_grpc.RolloutsStub(self.channel)
        self.policies = policies_pb2_grpc.PoliciesStub(self.channel)
        self.rewards = rewards_pb2_grpc.RewardsStub(self.channel)

    # -- plumbing -------------------------------------------------------------------------

    @property
    def _call_metadata(self) -> tuple[tuple[str, str], ...]:
        return (("authorization", f"Bearer {self.token}"),) if self.token else ()

    async def _call(
        self, method: str, call: Callable[..., Awaitable[_Response]], request: Any, timeout: float | None = None
    ) -> _Response:
        """``await call(request)`` with the token and the deadline; a failure raises the
        matching :class:`~apprentice_client.errors.ApprenticeError` naming ``method``."""
        try:
            return await call(request, metadata=self._call_metadata, timeout=timeout or self.timeout)
        except grpc.RpcError as error:
            raise from_rpc_error(error, method) from None

    async def close(self) -> None:
        """Closes the channel (calls in flight are cancelled)."""
        await self.channel.close()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def wait_ready(self, timeout: float = 10.0) -> None:
        """Waits until the channel connects (raises ``Unavailable`` after ``timeout`` s)."""
        import asyncio

        try:
            await asyncio.wait_for(self.channel.channel_ready(), timeout)
        except asyncio.TimeoutError:
            raise ApprenticeError(
                grpc.StatusCode.UNAVAILABLE, f"no server answered at {self.address} within {timeout} s"
            ) from None

    # -- runs -----------------------------------------------------------------------------

    async def create_run(self, spec: Mapping[str, Any] | pb.RunSpec, *, if_absent: bool = False) -> pb.Run:
        """Creates a run (admin token); see :meth:`Client.create_run`."""
        request = runs_pb2.CreateRunRequest(spec=run_spec(spec), if_absent=if_absent)
        return await self._call("Runs.CreateRun", self.runs.CreateRun, request)

    async def get_run(self, run_id: str) -> pb.Run:
        return await self._call("Runs.GetRun", self.runs.GetRun, runs_pb2.GetRunRequest(run_id=run_id))

    async def list_runs(self, *, include_archived: bool = False) -> list[pb.Run]:
        """Every run, oldest first; the archived ones only with ``include_archived``."""
        request = runs_pb2.ListRunsRequest(include_archived=include_archived)
        response = await self._call("Runs.ListRuns", self.runs.ListRuns, request)
        return list(response.runs)

    async def cancel_run(self, run_id: str) -> pb.Run:
        """Stops a running run (admin token); see :meth:`Client.cancel_run`."""
        return await self._call("Runs.CancelRun", self.runs.CancelRun, runs_pb2.CancelRunRequest(run_id=run_id))

    async def delete_run(self, run_id: str, *, force: bool = False) -> int:
        """Removes a finished run and returns its steps removed; see :meth:`Client.delete_run`."""
        request = runs_pb2.DeleteRunRequest(run_id=run_id, force=force)
        response = await self._call("Runs.DeleteRun", self.runs.DeleteRun, request)
        return int(response.steps)

    async def archive_run(self, run_id: str, archived: bool = True) -> pb.Run:
        """Hides a run from :meth:`list_runs` (or brings it back); see :meth:`Client.archive_run`."""
        request = runs_pb2.ArchiveRunRequest(run_id=run_id, archived=archived)
        return await self._call("Runs.ArchiveRun", self.runs.ArchiveRun, request)

    # -- policies -------------------------------------------------------------------------

    async def get_policy_message(
        self, run_id: str, version: int = 0, known_version: int = 0
    ) -> policies_pb2.GetPolicyResponse:
        request = policies_pb2.GetPolicyRequest(run_id=run_id, version=version, known_version=known_version)
        return await self._call("Policies.GetPolicy", self.policies.GetPolicy, request)

    async def get_policy(self, run_id: str, version: int = 0) -> LocalPolicy:
        """A version's weights as a :class:`LocalPolicy` (0: the newest)."""
        response = await self.get_policy_message(run_id, version=version)
        return LocalPolicy.from_proto(response.policy)

    async def policy_onnx(self, run_id: str, version: int = 0, observation: str | None = None) -> bytes:
        """A version as an ONNX model's bytes (``Policies.GetPolicyOnnx``, 0: the newest); see
        :meth:`Client.policy_onnx` for its inputs, outputs and ``observation``."""
        request = _onnx_request(run_id, version, observation)
        return (await self._call("Policies.GetPolicyOnnx", self.policies.GetPolicyOnnx, request)).model

    async def save_policy_onnx(
        self, run_id: str, path: str | os.PathLike[str], version: int = 0, observation: str | None = None
    ) -> Path:
        """Writes :meth:`policy_onnx` to ``path`` (a temporary name first, renamed at the end)
        and returns the path."""
        return _write_whole(Path(path), await self.policy_onnx(run_id, version=version, observation=observation))

    async def watch_policy(
        self, run_id: str, after_version: int = 0, include_weights: bool = True, timeout: float | None = None
    ) -> AsyncIterator[PolicyUpdate]:
        """Yields each new version after ``after_version`` (0: the current one first); ends
        after the run completes. ``timeout`` bounds the whole stream."""
        request = policies_pb2.WatchPolicyRequest(
            run_id=run_id, after_version=after_version, include_weights=include_weights
        )
        stream = self.policies.WatchPolicy(request, metadata=self._call_metadata, timeout=timeout)
        try:
            async for update in stream:
                yield PolicyUpdate(
                    version=update.version,
                    beta=update.beta,
                    iteration=update.iteration,
                    status=update.status,
                    best_version=update.best_version,
                    policy=LocalPolicy.from_proto(update.policy) if update.HasField("policy") else None,
                )
        except grpc.RpcError as error:
            raise from_rpc_error(error, "Policies.WatchPolicy") from None
        finally:
            stream.cancel()

    async def act(
        self, run_id: str, observations: Observations, *, version: int = 0, t: int = 0, draw: float = 0.0
    ) -> np.ndarray:
        """The server's actions for a batch of states; see :meth:`Client.act`."""
        request = _act_request(run_id, observations, version, t, draw)
        return _actions_array(await self._call("Policies.Act", self.policies.Act, request))

    # -- rollouts -------------------------------------------------------------------------

    async def open_session(
        self, run_id: str, worker: str = "python", session_id: str = ""
    ) -> rollouts_pb2.OpenSessionResponse:
        """Opens a rollout session (or resumes ``session_id``)."""
        request = rollouts_pb2.OpenSessionRequest(run_id=run_id, worker=worker, session_id=session_id)
        return await self._call("Rollouts.OpenSession", self.rollouts.OpenSession, request)

    async def stream_steps(
        self, batches: AsyncIterator[rollouts_pb2.StepBatch] | Iterator[rollouts_pb2.StepBatch]
    ) -> AsyncIterator[rollouts_pb2.BatchAck]:
        """``Rollouts.StreamSteps``: sends numbered batches of a session and yields each ack (an
        ack means committed). The resend and reconnect rules are in ``rollouts.proto``; the
        blocking :class:`~apprentice_client.Worker` implements them."""
        stream = self.rollouts.StreamSteps(batches, metadata=self._call_metadata)
        try:
            async for ack in stream:
                yield ack
        except grpc.RpcError as error:
            raise from_rpc_error(error, "Rollouts.StreamSteps") from None
        finally:
            stream.cancel()

    async def report_evaluation(
        self,
        session_id: str,
        version: int,
        episodes: Iterable[EvaluationEpisode | Mapping[str, Any] | rollouts_pb2.EvaluationEpisode],
    ) -> rollouts_pb2.ReportEvaluationResponse:
        """Reports evaluation episodes of a version; see :meth:`Client.report_evaluation`."""
        request = rollouts_pb2.ReportEvaluationRequest(
            session_id=session_id, policy_version=version, episodes=[_episode_proto(e) for e in episodes]
        )
        return await self._call("Rollouts.ReportEvaluation", self.rollouts.ReportEvaluation, request)

    # -- datasets, rewards, resets (GUITAR, FILTER, MM) ------------------------------------

    async def upload_dataset(
        self,
        run_id: str,
        name: str,
        kind: str,
        transitions: Iterable[Transition | Mapping[str, Any]],
        chunk_size: int = 1024,
    ) -> rewards_pb2.DatasetInfo:
        """Streams a dataset into a run (admin token); see :meth:`Client.upload_dataset`."""
        chunks = dataset_chunks(run_id, name, kind, transitions, chunk_size)
        try:
            return await self.rewards.UploadDataset(chunks, metadata=self._call_metadata, timeout=self.timeout)
        except grpc.RpcError as error:
            raise from_rpc_error(error, "Rewards.UploadDataset") from None

    async def list_datasets(self, run_id: str) -> list[rewards_pb2.DatasetInfo]:
        request = rewards_pb2.ListDatasetsRequest(run_id=run_id)
        response = await self._call("Rewards.ListDatasets", self.rewards.ListDatasets, request)
        return list(response.datasets)

    async def delete_dataset(self, run_id: str, name: str) -> int:
        request = rewards_pb2.DeleteDatasetRequest(run_id=run_id, name=name)
        response = await self._call("Rewards.DeleteDataset", self.rewards.DeleteDataset, request)
        return response.transitions

    async def reward(
        self,
        run_id: str,
        observations: Observations,
        actions: Sequence[ActionLike] | None = None,
        version: int = 0,
    ) -> tuple[int, np.ndarray]:
        """The learned reward of a batch of states; see :meth:`Client.reward`."""
        request = rewards_pb2.RewardRequest(
            run_id=run_id,
            observations=_observations_flat(observations),
            actions=[to_action(a) for a in (actions or [])],
            version=version,
        )
        response = await self._call("Rewards.Reward", self.rewards.Reward, request)
        return response.version, np.asarray(response.rewards, dtype=np.float64)

    async def get_discriminator(self, run_id: str, version: int = 0) -> rewards_pb2.Discriminator:
        request = rewards_pb2.GetDiscriminatorRequest(run_id=run_id, version=version)
        return await self._call("Rewards.GetDiscriminator", self.rewards.GetDiscriminator, request)

    async def sample_resets(
        self,
        run_id: str,
        n: int,
        distribution: str = "mixture",
        *,
        expert_weight: float | None = None,
        seed: int = 0,
        roll_in: bool = False,
    ) -> rewards_pb2.SampleResetsResponse:
        """States drawn from a reset distribution; see :meth:`Client.sample_resets`."""
        if distribution not in RESET_DISTRIBUTIONS:
            raise ValueError(f"distribution: {distribution!r} is not one of {', '.join(RESET_DISTRIBUTIONS)}")
        request = rewards_pb2.SampleResetsRequest(
            run_id=run_id, n=n, distribution=RESET_DISTRIBUTIONS[distribution], seed=seed, roll_in=roll_in
        )
        if expert_weight is not None:
            request.expert_weight = expert_weight
        return await self._call("Rewards.SampleResets", self.rewards.SampleResets, request)
