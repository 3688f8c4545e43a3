"""The gRPC client: runs, policies, remote acting, datasets, rewards and resets.

::

    from apprentice_client import Client

    client = Client("127.0.0.1:50051", token="...")
    run = client.create_run({...})              # the JSON of POST /v1/runs, or a RunSpec
    policy = client.get_policy(run.id)          # a LocalPolicy (numpy)
    actions = client.act(run.id, observations)  # Policies.Act, evaluated by the server

Every call presents ``authorization: Bearer <token>`` and raises an
:class:`~apprentice_client.errors.ApprenticeError` subclass (with the status code and the
server's message) when it fails.
"""

from __future__ import annotations

import ipaddress
import os
import socket
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeAlias, TypeVar

import grpc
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
from .errors import ApprenticeError, from_rpc_error
from .policy import LocalPolicy
from .spec import run_spec

__all__ = ["Client", "Transition", "PolicyUpdate", "EvaluationEpisode", "DATASET_KINDS", "RESET_DISTRIBUTIONS"]

#: The server's message size limit (``MAX_MESSAGE_BYTES``), used for both directions.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

DATASET_KINDS = {
    "expert": rewards_pb2.DATASET_KIND_EXPERT,
    "offline": rewards_pb2.DATASET_KIND_OFFLINE,
}

RESET_DISTRIBUTIONS = {
    "start": rewards_pb2.RESET_DISTRIBUTION_START,
    "expert": rewards_pb2.RESET_DISTRIBUTION_EXPERT,
    "mixture": rewards_pb2.RESET_DISTRIBUTION_MIXTURE,
}

_Request = TypeVar("_Request")
_Response = TypeVar("_Response")

#: One state, or a batch of them (a (batch, observation_dim) array or nested sequences).
Observations: TypeAlias = Sequence[float] | Sequence[Sequence[float]] | np.ndarray
#: A discrete action's index, a continuous action's values, or an ``Action`` message.
ActionLike: TypeAlias = int | np.integer | float | Sequence[float] | np.ndarray | pb.Action


@dataclass
class Transition:
    """One step of a demonstration for :meth:`Client.upload_dataset`."""

    episode: int
    t: int
    observation: Sequence[float]
    action: ActionLike
    simulator_state: Sequence[float] = field(default_factory=list)


@dataclass
class PolicyUpdate:
    """One message of ``WatchPolicy``: a new version, the β of the iteration that rolls it out,
    the run's status, and the policy itself when weights were asked for."""

    version: int
    beta: float
    iteration: int
    status: int
    best_version: int
    policy: LocalPolicy | None

    @property
    def completed(self) -> bool:
        return self.status == pb.RUN_STATUS_COMPLETED

    @property
    def cancelled(self) -> bool:
        return self.status == pb.RUN_STATUS_CANCELLED


@dataclass
class EvaluationEpisode:
    """One evaluation episode of a policy version, as :meth:`Client.report_evaluation` sends
    it: the seed the simulator was reset with (it names the episode within its version), the
    sum of the rewards, the steps, and named measures of your own (e.g. ``crashes``,
    ``success``: names of ``A-Z a-z 0-9 _ . -`` starting with a letter or ``_``)."""

    seed: int
    total_return: float
    steps: int
    metrics: Mapping[str, float] = field(default_factory=dict)


def _episode_proto(
    episode: EvaluationEpisode | Mapping[str, Any] | rollouts_pb2.EvaluationEpisode,
) -> rollouts_pb2.EvaluationEpisode:
    if isinstance(episode, rollouts_pb2.EvaluationEpisode):
        return episode
    if isinstance(episode, Mapping):
        episode = EvaluationEpisode(**episode)
    return rollouts_pb2.EvaluationEpisode(
        seed=int(episode.seed) % (1 << 64),
        total_return=float(episode.total_return),
        steps=int(episode.steps),
        metrics={str(k): float(v) for k, v in episode.metrics.items()},
    )


def to_action(action: ActionLike) -> pb.Action:
    """An ``Action`` message: an integer (Python or numpy) is a discrete index; a float, a
    sequence or an array holds the values of a continuous action. A multi-discrete action is
    passed as ``Action(indices=[...])``."""
    if isinstance(action, pb.Action):
        return action
    arr = np.asarray(action)
    if arr.ndim == 0 and arr.dtype.kind in "biu":
        return pb.Action(index=int(arr))
    return pb.Action(values=arr.astype(np.float32).ravel().tolist())


def _actions_array(response: policies_pb2.ActResponse) -> np.ndarray:
    """An ``Act`` response's actions: (batch,) int64 indices, (batch, components) int64
    indices of a multi-discrete space, or (batch, k) float32 values."""
    actions = list(response.actions)
    if actions and actions[0].indices:
        return np.asarray([list(a.indices) for a in actions], dtype=np.int64)
    if actions and not actions[0].values:
        return np.asarray([a.index for a in actions], dtype=np.int64)
    if not actions:
        return np.zeros(0)
    return np.asarray([list(a.values) for a in actions], dtype=np.float32)


def _channel_options(target: str) -> list[tuple[str, int | str]]:
    options: list[tuple[str, int | str]] = [
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        # Redial a restarted server promptly (gRPC's default first backoff is 1 s).
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 5000),
    ]
    scheme, _, addresses = target.partition(":")
    if scheme in ("ipv4", "ipv6") and "," in addresses:
        # gRPC's default :authority is the target's whole path, which a comma makes invalid
        # HTTP/2: the first replica's address stands for the service instead.
        options.append(("grpc.default_authority", addresses.split(",")[0]))
    return options


def _onnx_request(run_id: str, version: int, observation: str | None) -> policies_pb2.GetPolicyOnnxRequest:
    """The ``GetPolicyOnnx`` request for ``observation``, the input's type (``None``,
    ``"float32"`` or ``"uint8"``)."""
    kinds = {
        None: policies_pb2.ONNX_OBSERVATION_UNSPECIFIED,
        "float32": policies_pb2.ONNX_OBSERVATION_FLOAT32,
        "uint8": policies_pb2.ONNX_OBSERVATION_UINT8,
    }
    if observation not in kinds:
        raise ValueError(f"observation: {observation!r} is not an input type; use 'float32' or 'uint8'")
    return policies_pb2.GetPolicyOnnxRequest(run_id=run_id, version=version, observation=kinds[observation])


def _write_whole(target: Path, data: bytes) -> Path:
    """Writes ``data`` to ``target`` under a temporary name first, renamed at the end, so an
    interrupted write leaves no file that looks complete."""
    partial = target.with_name(f".{target.name}.partial-{os.getpid()}")
    try:
        partial.write_bytes(data)
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)
    return target


def dataset_chunks(
    run_id: str,
    name: str,
    kind: str,
    transitions: Iterable[Transition | Mapping[str, Any]],
    chunk_size: int = 1024,
) -> Iterator[rewards_pb2.DatasetChunk]:
    """The ``DatasetChunk`` messages of ``UploadDataset``: the first names the dataset and its
    kind, each holds up to ``chunk_size`` transitions. Raises ``ValueError`` for a kind that is
    neither ``"expert"`` nor ``"offline"`` at once, before any chunk is made."""
    if kind not in DATASET_KINDS:
        raise ValueError(f"kind: {kind!r} is not one of {', '.join(DATASET_KINDS)}")

    def proto(t: Transition | Mapping[str, Any]) -> rewards_pb2.Transition:
        if isinstance(t, Mapping):
            t = Transition(**t)
        return rewards_pb2.Transition(
            episode=int(t.episode),
            t=int(t.t),
            observation=np.asarray(t.observation, dtype=np.float32).ravel().tolist(),
            action=to_action(t.action),
            simulator_state=np.asarray(t.simulator_state, dtype=np.float32).ravel().tolist(),
        )

    def chunks() -> Iterator[rewards_pb2.DatasetChunk]:
        first = True
        batch: list[rewards_pb2.Transition] = []
        for t in transitions:
            batch.append(proto(t))
            if len(batch) >= chunk_size:
                yield rewards_pb2.DatasetChunk(
                    run_id=run_id,
                    name=name if first else "",
                    kind=DATASET_KINDS[kind] if first else rewards_pb2.DATASET_KIND_UNSPECIFIED,
                    transitions=batch,
                )
                first, batch = False, []
        if batch or first:
            yield rewards_pb2.DatasetChunk(
                run_id=run_id,
                name=name if first else "",
                kind=DATASET_KINDS[kind] if first else rewards_pb2.DATASET_KIND_UNSPECIFIED,
                transitions=batch,
            )

    return chunks()


def _observations_flat(observations: Observations) -> list[float]:
    flat: list[float] = np.asarray(observations, dtype=np.float32).ravel().tolist()
    return flat


def _act_request(run_id: str, observations: Observations, version: int, t: int, draw: float) -> policies_pb2.ActRequest:
    """An ``ActRequest``; a uint8 array (pixels) travels as ``observation_bytes``, which the
    server reads as ``b / 255``, as local inference does."""
    x = np.asarray(observations)
    if x.dtype == np.uint8:
        return policies_pb2.ActRequest(run_id=run_id, version=version, observation_bytes=x.tobytes(), t=t, draw=draw)
    return policies_pb2.ActRequest(
        run_id=run_id, version=version, observations=_observations_flat(observations), t=t, draw=draw
    )


def _address(address: str) -> str:
    for scheme in ("http://", "https://", "grpc://"):
        if address.startswith(scheme):
            return address[len(scheme) :].rstrip("/")
    return address


def _credentials(
    address: str | Sequence[str],
    credentials: grpc.ChannelCredentials | None,
    ca_file: str | os.PathLike[str] | None,
    client_cert: str | os.PathLike[str] | None,
    client_key: str | os.PathLike[str] | None,
) -> grpc.ChannelCredentials | None:
    """The channel's TLS credentials: ``credentials`` as given, or made from the PEM files
    (``grpc.ssl_channel_credentials``) when one is given or an address is ``https://``; with no
    ``ca_file`` the system's roots are trusted. ``None``: plaintext."""
    files = (ca_file, client_cert, client_key)
    if credentials is not None:
        if any(f is not None for f in files):
            raise ValueError("give credentials= or ca_file=/client_cert=/client_key=, not both")
        return credentials
    if (client_cert is None) != (client_key is None):
        raise ValueError("client_cert= and client_key= go together")
    addresses = [address] if isinstance(address, str) else list(address)
    https = any(str(a).strip().startswith("https://") for a in addresses)
    if not https and all(f is None for f in files):
        return None

    def read(path: str | os.PathLike[str] | None) -> bytes | None:
        return Path(path).read_bytes() if path is not None else None

    return grpc.ssl_channel_credentials(
        root_certificates=read(ca_file), private_key=read(client_key), certificate_chain=read(client_cert)
    )


def _target(address: str | Sequence[str]) -> str:
    """The gRPC target of one server address or several replicas' (a comma list or a
    sequence of ``host:port``, schemes allowed). Several become gRPC's static list
    (``ipv4:a:p,b:p``, or ``ipv6:``), which the channel's ``pick_first`` policy uses one at a
    time, moving to the next when one stops answering; host names are resolved to their first
    IPv4 address here, once. A target already in gRPC's ``ipv4:``/``ipv6:``/``dns:``/``unix:``
    form is kept as it is."""
    if isinstance(address, str):
        if address.startswith(("ipv4:", "ipv6:", "dns:", "unix:")):
            return address
        parts = [_address(a.strip()) for a in address.split(",")]
    else:
        parts = [_address(str(a).strip()) for a in address]
    if not parts or any(not p for p in parts):
        raise ValueError(f"the server address list {address!r} has an empty address")
    if len(parts) == 1:
        return parts[0]
    families = {_family(p) for p in parts}
    if families == {"ipv6"}:
        return "ipv6:" + ",".join(parts)
    return "ipv4:" + ",".join(_ipv4(p) for p in parts)


def _split_host_port(address: str) -> tuple[str, str]:
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise ValueError(f"the server address {address!r} is not host:port")
    return host, port


def _family(address: str) -> str:
    host, _ = _split_host_port(address)
    return "ipv6" if host.startswith("[") else "ipv4"


def _ipv4(address: str) -> str:
    """``address`` with its host as an IPv4 literal (a name resolved once)."""
    host, port = _split_host_port(address)
    if host.startswith("["):
        raise ValueError(f"the server list mixes IPv6 ({address!r}) with IPv4 addresses or names")
    try:
        ipaddress.IPv4Address(host)
        return address
    except ValueError:
        pass
    try:
        resolved = socket.getaddrinfo(host, int(port), socket.AF_INET, socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise ValueError(f"the server address {address!r} does not resolve: {err}") from err
    return f"{resolved[0][4][0]}:{port}"


class Client:
    """A connection to an apprentice server's gRPC API.

    Args:
        address: ``host:port`` of the gRPC API (``http://host:port`` is accepted too), or
            several replicas' as a comma list or a sequence: calls go to one at a time and move
            to the next when it stops answering, and a ``Worker`` resumes its session there.
        token: a bearer token of the admin, worker or labeler role, or ``None`` for a server
            without access control.
        credentials: ``grpc.ChannelCredentials`` for TLS; plaintext when ``None`` and the
            address is not ``https://``.
        ca_file: a PEM file of the CAs the server's certificate is checked against (a private
            CA; ``LocalServer(tls=True).ca_file``) instead of the system's roots; implies TLS.
        client_cert, client_key: a PEM client certificate and its key, for a server that asks
            for one (``serve --tls-client-ca``).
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
        options = _channel_options(self.address)
        if credentials is None:
            self.channel = grpc.insecure_channel(self.address, options=options)
        else:
            self.channel = grpc.secure_channel(self.address, credentials, options=options)
        self.runs = runs_pb2_grpc.RunsStub(self.channel)
        self.rollouts = rollouts_pb2_grpc.RolloutsStub(self.channel)
        self.policies = policies_pb2_grpc.PoliciesStub(self.channel)
        self.rewards = rewards_pb2_grpc.RewardsStub(self.channel)

    # -- plumbing -------------------------------------------------------------------------

    @property
    def metadata(self) -> list[tuple[str, str]]:
        """The call metadata: the bearer token, when there is one."""
        return list(self._call_metadata)

    @property
    def _call_metadata(self) -> tuple[tuple[str, str], ...]:
        """:attr:`metadata` in the form gRPC's calls take."""
        return (("authorization", f"Bearer {self.token}"),) if self.token else ()

    def _call(
        self,
        method: str,
        fn: grpc.UnaryUnaryMultiCallable[_Request, _Response],
        request: _Request,
        timeout: float | None = None,
    ) -> _Response:
        """``fn(request)`` with the token and the deadline; a failure raises the matching
        :class:`~apprentice_client.errors.ApprenticeError` naming ``method``."""
        try:
            return fn(request, metadata=self._call_metadata, timeout=timeout or self.timeout)
        except grpc.RpcError as error:
            raise from_rpc_error(error, method) from None

    def close(self) -> None:
        """Closes the channel."""
        self.channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Blocks until the channel connects (raises ``Unavailable`` after ``timeout`` s)."""
        try:
            grpc.channel_ready_future(self.channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise ApprenticeError(
                grpc.StatusCode.UNAVAILABLE, f"no server answered at {self.address} within {timeout} s"
            ) from None

    # -- runs -----------------------------------------------------------------------------

    def create_run(self, spec: Mapping[str, Any] | pb.RunSpec, *, if_absent: bool = False) -> pb.Run:
        """Creates a run (admin token). ``spec`` is a ``RunSpec`` or a dict in the HTTP API's
        JSON form (see :func:`apprentice_client.spec.run_spec`).

        With ``if_absent``, the newest run named ``spec.name`` is returned instead when there is
        one; its spec must equal this one, else :class:`Conflict` is raised.
        Concurrent callers create the run once."""
        request = runs_pb2.CreateRunRequest(spec=run_spec(spec), if_absent=if_absent)
        return self._call("Runs.CreateRun", self.runs.CreateRun, request)

    def get_run(self, run_id: str) -> pb.Run:
        """The run: status, iteration, counts, per-iteration summaries, best version."""
        return self._call("Runs.GetRun", self.runs.GetRun, runs_pb2.GetRunRequest(run_id=run_id))

    def list_runs(self, *, include_archived: bool = False) -> list[pb.Run]:
        """Every run, oldest first; the archived ones only with ``include_archived``."""
        request = runs_pb2.ListRunsRequest(include_archived=include_archived)
        return list(self._call("Runs.ListRuns", self.runs.ListRuns, request).runs)

    def cancel_run(self, run_id: str) -> pb.Run:
        """Stops a running run (admin token): its status becomes ``RUN_STATUS_CANCELLED``,
        its trainer stops, its workers' :meth:`Worker.run` return, and its data stays. A run
        cancelled already is returned as it is; a completed or failed one raises
        :class:`FailedPrecondition`."""
        return self._call("Runs.CancelRun", self.runs.CancelRun, runs_pb2.CancelRunRequest(run_id=run_id))

    def delete_run(self, run_id: str, *, force: bool = False) -> int:
        """Removes a finished run with every row of it (admin token) and returns the steps
        removed. A running run raises :class:`FailedPrecondition` unless ``force``, which
        cancels it first."""
        request = runs_pb2.DeleteRunRequest(run_id=run_id, force=force)
        return int(self._call("Runs.DeleteRun", self.runs.DeleteRun, request).steps)

    def archive_run(self, run_id: str, archived: bool = True) -> pb.Run:
        """Hides a run from :meth:`list_runs` (admin token); ``archived=False`` brings it
        back."""
        request = runs_pb2.ArchiveRunRequest(run_id=run_id, archived=archived)
        return self._call("Runs.ArchiveRun", self.runs.ArchiveRun, request)

    # -- policies -------------------------------------------------------------------------

    def get_policy_message(
        self, run_id: str, version: int = 0, known_version: int = 0
    ) -> policies_pb2.GetPolicyResponse:
        """The raw ``GetPolicy`` response (``unchanged`` and no weights when ``known_version``
        is already the newest)."""
        request = policies_pb2.GetPolicyRequest(run_id=run_id, version=version, known_version=known_version)
        return self._call("Policies.GetPolicy", self.policies.GetPolicy, request)

    def get_policy(self, run_id: str, version: int = 0) -> LocalPolicy:
        """A version's weights as a :class:`LocalPolicy` (0: the newest)."""
        response = self.get_policy_message(run_id, version=version)
        return LocalPolicy.from_proto(response.policy)

    def policy_onnx(self, run_id: str, version: int = 0, observation: str | None = None) -> bytes:
        """A version as an ONNX model (``Policies.GetPolicyOnnx``, 0: the newest): the bytes of a
        ``.onnx`` file, for ``onnxruntime.InferenceSession(model)``. It computes what ``act``
        computes, from the raw observations (input ``observation``; Forward Training adds
        ``t``, SMILe ``draw``) to the action (output ``action``, and ``probabilities`` for
        discrete actions); docs/deploying.md has the table. ``observation`` is the input's type,
        ``"float32"`` or ``"uint8"`` (read as ``b / 255``); ``None`` takes uint8 for a CNN whose
        observation is all image and float32 otherwise."""
        request = _onnx_request(run_id, version, observation)
        return self._call("Policies.GetPolicyOnnx", self.policies.GetPolicyOnnx, request).model

    def save_policy_onnx(
        self, run_id: str, path: str | os.PathLike[str], version: int = 0, observation: str | None = None
    ) -> Path:
        """Writes :meth:`policy_onnx` to ``path`` (under a temporary name first, renamed at the
        end, so an interrupted export leaves no file that looks complete) and returns the path."""
        return _write_whole(Path(path), self.policy_onnx(run_id, version=version, observation=observation))

    def watch_policy(
        self, run_id: str, after_version: int = 0, include_weights: bool = True, timeout: float | None = None
    ) -> Iterator[PolicyUpdate]:
        """Yields each new version after ``after_version`` (0: the current one first); ends
        after the run completes or is cancelled. ``timeout`` bounds the whole stream."""
        request = policies_pb2.WatchPolicyRequest(
            run_id=run_id, after_version=after_version, include_weights=include_weights
        )
        stream = self.policies.WatchPolicy(request, metadata=self._call_metadata, timeout=timeout)
        try:
            for update in stream:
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

    def act(
        self, run_id: str, observations: Observations, *, version: int = 0, t: int = 0, draw: float = 0.0
    ) -> np.ndarray:
        """The server's actions for a batch of states (``Policies.Act``).

        ``observations`` is one state or a (batch, observation_dim) array; a uint8 array
        travels as bytes and reads as ``b / 255``. Returns (batch,) int64 action indices for a
        discrete run, (batch, components) int64 indices for a multi-discrete one, (batch, k)
        float32 values for a continuous one. ``t`` is the step within the episode (Forward
        Training), ``draw`` a uniform number in [0, 1) that picks a mixture's part (SMILe).
        """
        request = _act_request(run_id, observations, version, t, draw)
        return _actions_array(self._call("Policies.Act", self.policies.Act, request))

    # -- sessions (used by the Worker) ----------------------------------------------------

    def open_session(
        self, run_id: str, worker: str = "python", session_id: str = ""
    ) -> rollouts_pb2.OpenSessionResponse:
        """Opens a rollout session (or resumes ``session_id`` after a reconnect)."""
        request = rollouts_pb2.OpenSessionRequest(run_id=run_id, worker=worker, session_id=session_id)
        return self._call("Rollouts.OpenSession", self.rollouts.OpenSession, request)

    def report_evaluation(
        self,
        session_id: str,
        version: int,
        episodes: Iterable[EvaluationEpisode | Mapping[str, Any] | rollouts_pb2.EvaluationEpisode],
    ) -> rollouts_pb2.ReportEvaluationResponse:
        """Reports evaluation episodes of policy ``version`` (``Rollouts.ReportEvaluation``):
        the learner alone (beta = 0) in your simulator, one :class:`EvaluationEpisode` (or a
        dict with its keys) per episode. The server counts the first ``evaluation_episodes``
        distinct seeds of each version, and a seed it already has is a duplicate, so resending
        a report is harmless. Returns how many episodes were stored, duplicates and surplus,
        the version's evaluation so far and the run's best version."""
        request = rollouts_pb2.ReportEvaluationRequest(
            session_id=session_id, policy_version=version, episodes=[_episode_proto(e) for e in episodes]
        )
        return self._call("Rollouts.ReportEvaluation", self.rollouts.ReportEvaluation, request)

    # -- datasets, rewards, resets (GUITAR, FILTER, MM) ------------------------------------

    def upload_dataset(
        self,
        run_id: str,
        name: str,
        kind: str,
        transitions: Iterable[Transition | Mapping[str, Any]],
        chunk_size: int = 1024,
    ) -> rewards_pb2.DatasetInfo:
        """Streams a dataset of ``kind`` ``"expert"`` or ``"offline"`` into a run (admin
        token); stored in one transaction when the stream ends. ``transitions`` are
        :class:`Transition` objects or dicts with the same keys."""
        chunks = dataset_chunks(run_id, name, kind, transitions, chunk_size)
        try:
            return self.rewards.UploadDataset(chunks, metadata=self._call_metadata, timeout=self.timeout)
        except grpc.RpcError as error:
            raise from_rpc_error(error, "Rewards.UploadDataset") from None

    def list_datasets(self, run_id: str) -> list[rewards_pb2.DatasetInfo]:
        request = rewards_pb2.ListDatasetsRequest(run_id=run_id)
        return list(self._call("Rewards.ListDatasets", self.rewards.ListDatasets, request).datasets)

    def delete_dataset(self, run_id: str, name: str) -> int:
        """Removes a dataset; returns how many transitions it held."""
        request = rewards_pb2.DeleteDatasetRequest(run_id=run_id, name=name)
        return self._call("Rewards.DeleteDataset", self.rewards.DeleteDataset, request).transitions

    def reward(
        self,
        run_id: str,
        observations: Observations,
        actions: Sequence[ActionLike] | None = None,
        version: int = 0,
    ) -> tuple[int, np.ndarray]:
        """The learned reward of a batch of states (and, optionally, one action each) under a
        discriminator version (0: the newest). Returns ``(version, rewards)``."""
        request = rewards_pb2.RewardRequest(
            run_id=run_id,
            observations=_observations_flat(observations),
            actions=[to_action(a) for a in (actions or [])],
            version=version,
        )
        response = self._call("Rewards.Reward", self.rewards.Reward, request)
        return response.version, np.asarray(response.rewards, dtype=np.float64)

    def get_discriminator(self, run_id: str, version: int = 0) -> rewards_pb2.Discriminator:
        """A version of the learned reward (0: the newest): weights, E_expert[r], E_learner[r],
        the IPM gap, the loss."""
        request = rewards_pb2.GetDiscriminatorRequest(run_id=run_id, version=version)
        return self._call("Rewards.GetDiscriminator", self.rewards.GetDiscriminator, request)

    def watch_discriminator(
        self, run_id: str, after_version: int = 0, timeout: float | None = None
    ) -> Iterator[rewards_pb2.Discriminator]:
        """The current discriminator version (or those after ``after_version``), then each new
        one; ends after the run completes."""
        request = rewards_pb2.WatchDiscriminatorRequest(run_id=run_id, after_version=after_version)
        stream = self.rewards.WatchDiscriminator(request, metadata=self._call_metadata, timeout=timeout)
        try:
            yield from stream
        except grpc.RpcError as error:
            raise from_rpc_error(error, "Rewards.WatchDiscriminator") from None
        finally:
            stream.cancel()

    def sample_resets(
        self,
        run_id: str,
        n: int,
        distribution: str = "mixture",
        *,
        expert_weight: float | None = None,
        seed: int = 0,
        roll_in: bool = False,
    ) -> rewards_pb2.SampleResetsResponse:
        """``n`` states drawn from one of the run's reset distributions: ``"start"`` (mu),
        ``"expert"`` (rho_E) or ``"mixture"`` (rho_mix, with ``expert_weight`` or the run's).
        Each state has its observation, simulator state, step t and source pool."""
        if distribution not in RESET_DISTRIBUTIONS:
            raise ValueError(f"distribution: {distribution!r} is not one of {', '.join(RESET_DISTRIBUTIONS)}")
        request = rewards_pb2.SampleResetsRequest(
            run_id=run_id, n=n, distribution=RESET_DISTRIBUTIONS[distribution], seed=seed, roll_in=roll_in
        )
        if expert_weight is not None:
            request.expert_weight = expert_weight
        return self._call("Rewards.SampleResets", self.rewards.SampleResets, request)
