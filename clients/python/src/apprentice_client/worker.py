"""A rollout worker for any gymnasium environment and any expert.

The :class:`Worker` does in Python what apprentice's Rust worker (``src/worker/``) does for the
built-in simulators:

1. it opens a session for the run (``Rollouts.OpenSession``), which names the policy version
   to roll out and its beta, and fetches that version's weights;
2. it runs episodes of the run's rollout policy: for DAgger the beta-mixture
   pi_i = beta_i expert + (1 - beta_i) learner_i, where at every step the learner proposes an
   action, a coin with probability beta_i picks whether the expert's action is executed, and
   the expert labels the state (``expert_label``); for the other algorithms the :class:`Gate`
   (a port of ``src/algo/rollout.rs``) decides who acts and which steps are aggregated;
3. it streams the steps in numbered batches (``Rollouts.StreamSteps``) through an
   :class:`Uplink` that keeps up to 8 batches in flight, forgets a batch only once its ack
   says it is committed, and after a dropped connection resumes the session and resends what
   the server had not committed (nothing lost, nothing stored twice);
4. when an ack names a newer policy version it fetches it and starts a fresh episode under
   it; when the ack says the iteration's quota is met it waits on ``Policies.WatchPolicy``
   for the next version; it stops when the run completes, or when an ack says
   ``run_cancelled`` (an admin cancelled the run; ``WatchPolicy`` ends then too).

Every episode ends committed (the worker waits for its acks), so the server's quota counts
whole episodes.

The server cuts every iteration exactly at its quota (what arrives past it is stored as
surplus, outside D, never labeled), and tells each session what the iteration still wants
(``wants`` in the session and every ack). The worker rolls out no more: under a step quota it
sends its last batch the moment the steps wanted are out, mid-episode; under an episode quota
it starts an episode only while more are wanted than are finished or under way anywhere, and
otherwise waits for the next version, for at most :data:`STALL` seconds (a worker that died
mid-episode must not hold the others back).

For runs whose validation comes from the workers (a simulator of your own: the server cannot
run it), the worker also scores each new policy version: before it collects under a version
(and once more when the run completes, for the last one) it runs ``evaluation_episodes``
episodes with the learner alone (beta = 0) on fixed seeds, and reports their returns, steps
and your named metrics with ``Rollouts.ReportEvaluation``. The server picks the run's best
version from those reports by a race: where versions are within noise of the best one it
asks for more episodes of them on given seeds (``evaluation_requests`` in the report's answer
and in the acks), which the worker runs and reports between iterations, as it does its own.
"""

from __future__ import annotations

import functools
import itertools
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import grpc
import numpy as np

from ._proto import policies_pb2, rollouts_pb2
from ._proto import types_pb2 as pb
from .client import Client, EvaluationEpisode
from .errors import RETRYABLE_CODES, ApprenticeError, from_rpc_error
from .frames import render_frame
from .live import HELP, LEARNER, WAIT, LiveLink, uncertainty
from .policy import LocalPolicy

__all__ = ["Worker", "WorkerStats", "EpisodeRecord", "EvaluationRecord", "Gate", "Decision", "Uplink"]

#: Steps per batch by default (as the Rust worker).
DEFAULT_BATCH_STEPS = 256
#: Batches sent ahead of their acks.
WINDOW = 8
BACKOFF_START = 0.1
BACKOFF_MAX = 5.0
#: Reconnect attempts before giving up on a dead server.
MAX_RECONNECTS = 40
#: Seconds a worker told that no more episodes are wanted (those under way elsewhere are
#: enough) waits for the next version before it rolls one out anyway (as the Rust worker).
STALL = 10.0

Expert = Callable[[np.ndarray], Any]
_T = TypeVar("_T")

# The algorithms that learn from uploaded datasets: their workers roll out the learner alone and
# label nothing.
_FROM_DATASETS = {
    pb.ALGORITHM_MM,
    pb.ALGORITHM_FILTER,
    pb.ALGORITHM_GUITAR,
    pb.ALGORITHM_BC_EXPERT,
    pb.ALGORITHM_BC_MIXED,
}
# Inverse RL proper: its rollouts keep the simulator state (MM resets to the learner's states).
_INVERSE_RL = {pb.ALGORITHM_MM, pb.ALGORITHM_FILTER, pb.ALGORITHM_GUITAR}
# Quantile window entries needed before the query-efficient threshold means anything.
_MIN_WINDOW = 20


def _retryable(error: grpc.RpcError) -> bool:
    return hasattr(error, "code") and error.code() in RETRYABLE_CODES


# ---------------------------------------------------------------------------------------------
# Who acts: the algorithms' rollout rules (src/algo/rollout.rs)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Decision:
    """What to do at one step."""

    #: Execute the expert's action (else the learner's).
    expert_executes: bool = False
    #: The step belongs in the dataset D: label it (or have it labeled).
    aggregate: bool = True
    #: Control passed from the learner to the expert at this step.
    takeover: bool = False
    #: The last step worth rolling out (Forward Training's block ends here).
    last: bool = False


class Gate:
    """The per-worker state of an algorithm's rollout rule for one iteration:

    ============================  ==========================================  ======================
    algorithm                     executes                                    aggregated steps
    ============================  ==========================================  ======================
    BC, DART                      the expert (DART: with fitted noise)        all
    DAgger, SMILe                 the expert with probability beta_i          all
    Forward Training              learned parts before block i, then expert   block i; episode ends
    HG-DAgger                     learner; expert from takeover until calm    takeover steps
    query-efficient               learner; expert while the ensemble unsure   the steps asked about
    MM, FILTER, GUITAR, BC bases  the learner                                 none
    ============================  ==========================================  ======================

    HG-DAgger and query-efficient roll out the expert alone in iteration 1.
    """

    def __init__(self, spec: pb.RunSpec, iteration: int, beta: float) -> None:
        self.algorithm = spec.algorithm
        self.iteration = iteration
        self.beta = beta
        options = spec.options
        k = max(1, options.forward_steps_per_part if options.HasField("forward_steps_per_part") else 1)
        start = max(0, iteration - 1) * k
        self.block = (start, start + k)
        self.release = options.takeover_release if options.HasField("takeover_release") else 5
        self.query_fraction = options.query_fraction if options.HasField("query_fraction") else 0.1
        self.window = options.query_window if options.HasField("query_window") else 2000
        labeling = spec.labeling
        self.budget = labeling.budget_per_iteration if labeling.HasField("budget_per_iteration") else None
        self.expert_in_control = False
        self.calm = 0
        self.recent: deque[float] = deque()
        #: Labels asked for in this iteration by this worker.
        self.asked = 0

    def start_episode(self) -> None:
        """A new episode starts with the learner in control (the disagreement history stays)."""
        self.expert_in_control = False
        self.calm = 0

    def threshold(self) -> float | None:
        """The (1 - query_fraction) quantile of the recent disagreements."""
        if len(self.recent) < _MIN_WINDOW:
            return None
        ordered = sorted(self.recent)
        rank = int(np.floor((1.0 - self.query_fraction) * len(ordered)))
        return ordered[min(rank, len(ordered) - 1)]

    def _budget_left(self) -> bool:
        return self.budget is None or self.asked < self.budget

    def decide(
        self,
        t: int,
        rng: np.random.Generator,
        would_intervene: Callable[[], bool],
        disagreement: Callable[[], float],
    ) -> Decision:
        """Decides step ``t`` of the current episode."""
        expert_executes, aggregate, takeover, last = False, True, False, False
        a = self.algorithm
        if a in (pb.ALGORITHM_BC, pb.ALGORITHM_DAGGER, pb.ALGORITHM_SMILE, pb.ALGORITHM_DART):
            expert_executes = self.beta >= 1.0 or (self.beta > 0.0 and rng.random() < self.beta)
        elif a in _FROM_DATASETS:
            aggregate = False
        elif a == pb.ALGORITHM_FORWARD:
            start, end = self.block
            expert_executes = t >= start
            aggregate = start <= t < end
            last = t + 1 >= end
        elif a in (pb.ALGORITHM_HG_DAGGER, pb.ALGORITHM_QUERY_EFFICIENT) and self.iteration <= 1:
            expert_executes = True
        elif a == pb.ALGORITHM_HG_DAGGER:
            unsafe = bool(would_intervene())
            if not self.expert_in_control and unsafe:
                self.expert_in_control = True
                self.calm = 0
                takeover = True
            elif self.expert_in_control:
                self.calm = 0 if unsafe else self.calm + 1
            expert_executes = self.expert_in_control
            aggregate = self.expert_in_control
            if self.expert_in_control and self.calm >= self.release:
                self.expert_in_control = False
        elif a == pb.ALGORITHM_QUERY_EFFICIENT:
            d = float(disagreement())
            tau = self.threshold()
            self.recent.append(d)
            if len(self.recent) > self.window:
                self.recent.popleft()
            ask = tau is not None and d > tau and self._budget_left()
            takeover = ask and not self.expert_in_control
            self.expert_in_control = ask
            expert_executes = ask
            aggregate = ask
        if aggregate:
            self.asked += 1
        return Decision(expert_executes, aggregate, takeover, last)


# ---------------------------------------------------------------------------------------------
# The uplink: numbered batches, a window in flight, reconnects (src/worker/uplink.rs)
# ---------------------------------------------------------------------------------------------


class _Closed:
    """Put on an ack queue when the server ends the stream."""


class _Stream:
    """One ``StreamSteps`` call: a request queue feeding the call and a thread that reads the
    acks (or the error that ends it) into an ack queue."""

    def __init__(self, client: Client) -> None:
        self.requests: queue.Queue[rollouts_pb2.StepBatch | None] = queue.Queue()
        self.acks: queue.Queue[Any] = queue.Queue()

        def outgoing() -> Iterator[rollouts_pb2.StepBatch]:
            while True:
                batch = self.requests.get()
                if batch is None:
                    return
                yield batch

        self.call = client.rollouts.StreamSteps(outgoing(), metadata=client._call_metadata)
        self.thread = threading.Thread(target=self._read, daemon=True, name="apprentice-acks")
        self.thread.start()

    def _read(self) -> None:
        try:
            for ack in self.call:
                self.acks.put(ack)
            self.acks.put(_Closed())
        except grpc.RpcError as error:
            self.acks.put(error)

    def close(self) -> None:
        self.requests.put(None)
        self.call.cancel()


class Uplink:
    """The worker's end of ``StreamSteps``.

    Every batch stays in :attr:`unacked` until its ack arrives (an ack means committed). When
    the stream breaks, the uplink waits with exponential backoff, resumes the session with
    ``OpenSession(session_id)`` (whose ``last_sequence`` says which batches did commit), drops
    those, and resends the rest in order on a new stream; the server acknowledges a batch at
    or below the session's last sequence as a duplicate and stores it no second time.
    """

    def __init__(self, client: Client, run_id: str, session_id: str) -> None:
        self.client = client
        self.run_id = run_id
        self.session_id = session_id
        self.next_sequence = 1
        self.unacked: deque[rollouts_pb2.StepBatch] = deque()
        #: The steps of each unacknowledged batch (by sequence) that count toward the quota.
        self.counted: dict[int, int] = {}
        self.stream: _Stream | None = None
        #: Batches resent after reconnects, and reconnects (for reports and tests).
        self.resent = 0
        self.reconnects = 0

    def connect(self) -> _Stream:
        """Opens a new ``StreamSteps`` call."""
        self.stream = _Stream(self.client)
        return self.stream

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
            self.stream = None

    def unacked_counted(self) -> int:
        """The steps of the batches still unacknowledged that count toward the quota."""
        return sum(self.counted.values())

    def send(self, steps: Sequence[rollouts_pb2.Step], counted: int = 0) -> list[rollouts_pb2.BatchAck]:
        """Queues a batch (``counted`` of its steps count toward the quota), sends it, and
        returns the acks that arrived, keeping at most :data:`WINDOW` batches in flight."""
        batch = rollouts_pb2.StepBatch(session_id=self.session_id, sequence=self.next_sequence, steps=steps)
        self.next_sequence += 1
        self.unacked.append(batch)
        self.counted[batch.sequence] = counted
        if self.stream is None:
            self._reconnect()
        else:
            self.stream.requests.put(batch)
        acks = []
        while len(self.unacked) > WINDOW:
            acks.append(self._next_ack())
        # Acks that have already arrived are taken now, so the worker hears promptly that a new
        # version is out or that the iteration's quota is met.
        while self.unacked and self.stream is not None:
            try:
                item = self.stream.acks.get_nowait()
            except queue.Empty:
                break
            ack = self._handle(item)
            if ack is not None:
                acks.append(ack)
        return acks

    def flush(self) -> list[rollouts_pb2.BatchAck]:
        """Waits until every sent batch is acknowledged."""
        acks = []
        while self.unacked:
            acks.append(self._next_ack())
        return acks

    def _settle(self, ack: rollouts_pb2.BatchAck) -> None:
        self._forget(ack.sequence)

    def _forget(self, sequence: int) -> None:
        """Drops every batch up to ``sequence``: committed."""
        while self.unacked and self.unacked[0].sequence <= sequence:
            self.counted.pop(self.unacked.popleft().sequence, None)

    def _handle(self, item: Any) -> rollouts_pb2.BatchAck | None:
        """An ack (settled and returned), or the end of the stream (reconnects, or raises a
        non-retryable error)."""
        if isinstance(item, rollouts_pb2.BatchAck):
            self._settle(item)
            return item
        if isinstance(item, grpc.RpcError) and not _retryable(item):
            raise from_rpc_error(item, "Rollouts.StreamSteps")
        self._reconnect()
        return None

    def _next_ack(self) -> rollouts_pb2.BatchAck:
        while True:
            if self.stream is None:
                self._reconnect()
                continue
            ack = self._handle(self.stream.acks.get())
            if ack is not None:
                return ack

    def _reconnect(self) -> None:
        """Backs off, resumes the session, and resends every batch the server has not committed."""
        self.close()
        delay = BACKOFF_START
        last: ApprenticeError | None = None
        for _ in range(MAX_RECONNECTS):
            time.sleep(delay)
            delay = min(delay * 2, BACKOFF_MAX)
            try:
                self._resume()
                self.reconnects += 1
                return
            except ApprenticeError as error:
                if not error.retryable:
                    raise
                last = error
        raise last or ApprenticeError(grpc.StatusCode.UNAVAILABLE, "no reconnect attempted")

    def _resume(self) -> None:
        opened = self.client.open_session(self.run_id, worker="", session_id=self.session_id)
        self._forget(opened.last_sequence)
        stream = self.connect()
        for batch in list(self.unacked):
            self.resent += 1
            stream.requests.put(batch)


# ---------------------------------------------------------------------------------------------
# The worker
# ---------------------------------------------------------------------------------------------


@dataclass
class EpisodeRecord:
    """One episode the worker rolled out."""

    episode: int
    #: The policy version and beta it acted under (the version is the iteration it belongs to).
    version: int
    beta: float
    steps: int
    #: The sum of the environment's rewards.
    total_reward: float
    #: Steps where the expert's action was executed, and steps aggregated into D.
    expert_steps: int
    aggregated_steps: int
    #: Whether the episode ended by itself (done) rather than being cut at a version change.
    finished: bool
    #: The seed the environment was reset with (``None``: unseeded).
    seed: int | None = None
    #: The sub-environment it ran in (a :class:`~apprentice_client.VectorWorker`'s lane; 0
    #: for the single worker).
    env_index: int = 0


@dataclass
class EvaluationRecord:
    """One evaluation episode the worker ran: the learner alone (beta = 0)."""

    #: The policy version it evaluated and the seed the environment was reset with.
    version: int
    seed: int
    total_return: float = 0.0
    steps: int = 0
    #: How it ended: by the environment (``terminated`` / ``truncated``) or at the horizon.
    terminated: bool = False
    truncated: bool = False
    #: The ``info`` of every step, for ``evaluation_metrics`` to read.
    infos: list[dict[str, Any]] = field(default_factory=list)
    #: What ``evaluation_metrics`` returned (the metrics reported with the episode).
    metrics: dict[str, float] = field(default_factory=dict)
    #: The sub-environment it ran in (a :class:`~apprentice_client.VectorWorker`'s lane).
    env_index: int = 0


@dataclass
class WorkerStats:
    """What a :meth:`Worker.run` did."""

    steps: int = 0
    episodes: int = 0
    batches: int = 0
    resent_batches: int = 0
    reconnects: int = 0
    #: The versions the worker acted under, in order.
    versions: list[int] = field(default_factory=list)
    #: Every episode, in order.
    records: list[EpisodeRecord] = field(default_factory=list)
    completed: bool = False
    #: An admin cancelled the run (``Client.cancel_run``); the worker stopped.
    cancelled: bool = False
    #: Every evaluation episode, in order.
    evaluations: list[EvaluationRecord] = field(default_factory=list)
    #: The server's answer to each version's report, by version.
    reports: dict[int, rollouts_pb2.ReportEvaluationResponse] = field(default_factory=dict)

    def mean_return_by_version(self) -> dict[int, float]:
        """The mean total reward of the finished episodes under each version."""
        by: dict[int, list[float]] = {}
        for r in self.records:
            if r.finished:
                by.setdefault(r.version, []).append(r.total_reward)
        return {v: float(np.mean(rs)) for v, rs in sorted(by.items())}


@dataclass
class _Credit:
    """What the iteration still takes from this worker, as far as it knows: the server's
    ``wants`` of the last ack less the steps sent since. ``None``: no such bound."""

    steps: int | None = None
    episodes: int | None = None

    @staticmethod
    def full(spec: pb.RunSpec) -> _Credit:
        """The whole quota, for an iteration nothing is known of yet."""
        steps = spec.quota.steps
        if spec.labeling.HasField("budget_per_iteration"):
            steps = min(steps, spec.labeling.budget_per_iteration)
        episodes = spec.quota.episodes
        return _Credit(steps or None, episodes or None)

    @staticmethod
    def of(wants: rollouts_pb2.IterationWants, in_flight: int) -> _Credit:
        """The server's ``wants``, less ``in_flight`` steps that count and are not committed."""
        return _Credit(
            wants.steps - in_flight if wants.HasField("steps") else None,
            wants.episodes if wants.HasField("episodes") else None,
        )

    def episode_wanted(self) -> bool:
        """Whether a new episode is wanted (a hint: others may take it first)."""
        if self.episodes is not None and self.episodes > 0:
            return True
        if self.steps is not None:
            return self.steps > 0
        return self.episodes is None

    def steps_spent(self) -> bool:
        """Under a step quota alone: the steps wanted are out, so the worker stops mid-episode."""
        return self.episodes is None and self.steps is not None and self.steps <= 0

    def spend(self, counted: int) -> None:
        if self.steps is not None:
            self.steps -= counted


@dataclass
class _Acting:
    """What the worker acts with: a version of the learner and its beta, and what the
    iteration still wants."""

    version: int
    beta: float
    policy: LocalPolicy
    collecting: bool = True
    completed: bool = False
    cancelled: bool = False
    credit: _Credit = field(default_factory=_Credit)
    #: The episodes the race for the best version asks for, as the last ack said.
    requests: list[rollouts_pb2.EvaluationRequest] = field(default_factory=list)


@dataclass
class _Choice:
    """What a step does: the learner's proposal, the rollout rule's decision, the action that
    executes, the expert's label (if the step is labeled here) and the privileged state."""

    learner_action: int | np.ndarray
    decision: Decision
    executed: int | np.ndarray
    label: int | np.ndarray | None
    simulator_state: list[float]
    frame: rollouts_pb2.Frame | None = None
    #: The takeover segment of the person who drove this step (live runs; 0: nobody).
    segment: int = 0

    def message(
        self, episode: int, t: int, observation: np.ndarray, reward: float, done: bool, acting: _Acting
    ) -> rollouts_pb2.Step:
        """The step as it is streamed; ``observation`` is the one it was taken in."""
        step = rollouts_pb2.Step(
            episode=episode,
            t=t,
            executed_action=Worker._action_proto(self.executed),
            learner_action=Worker._action_proto(self.learner_action),
            reward=reward,
            done=done,
            policy_version=acting.version,
            beta=acting.beta,
            expert_executed=self.decision.expert_executes,
            simulator_state=self.simulator_state,
            takeover=self.decision.takeover,
        )
        # Pixels (a uint8 observation) travel as bytes: a quarter of the floats' size.
        if observation.dtype == np.uint8:
            step.observation_bytes = observation.tobytes()
        else:
            step.observation.extend(observation.tolist())
        if self.label is not None:
            step.expert_label.CopyFrom(Worker._action_proto(self.label))
        if not self.decision.aggregate:
            step.aggregate = False
        if self.frame is not None:
            step.frame.CopyFrom(self.frame)
        step.takeover_segment = self.segment
        return step


def _from_proto(space: pb.ActionSpace, action: pb.Action) -> int | np.ndarray:
    """A person's action off the control stream, as the environment takes it."""
    kind = space.WhichOneof("kind")
    if kind == "discrete":
        return int(action.index)
    if kind == "multi_discrete":
        return np.asarray(list(action.indices), dtype=np.int64)
    return np.asarray(list(action.values), dtype=np.float32)


def evaluation_seed(run_seed: int, episode: int) -> int:
    """The seed of evaluation episode ``episode`` (0-based), the one the server uses for its
    own evaluations (``src/algo/evaluate.rs``): the same for every version, and far from the
    seeds of training rollouts."""
    return (run_seed * 0x9E3779B97F4A7C15 + 0xE7A1_0000_0000 + episode) % (1 << 64)


def _episode_seed(seed: int, index: int, episode: int) -> int:
    """The Rust worker's episode seeds: seed * 0x2545F4914F6CDD1D + (index << 40) + episode."""
    return (seed * 0x2545F4914F6CDD1D + (index << 40) + episode) % (1 << 64)


class Worker:
    """Rolls out a run's policy in a gymnasium environment, labels with an expert, streams.

    Args:
        client: a :class:`~apprentice_client.Client` with a worker (or admin) token.
        run_id: the run to collect for.
        env: a gymnasium environment (anything with ``reset(seed=...) -> (obs, info)`` and
            ``step(action) -> (obs, reward, terminated, truncated, info)``) whose observations
            flatten to the run's ``observation_dim`` values and whose actions match the run's
            action space.
        expert: ``expert(observation) -> action``: an int for discrete runs, a sequence of
            floats for continuous ones. ``None`` for runs whose labels come from elsewhere
            (human or webhook labeling, inverse RL). See *The expert's calling convention*.
        simulator_state: ``simulator_state(env) -> sequence of floats``, the privileged state
            sent with steps that others label (human/webhook experts) and with inverse-RL
            rollouts (for resets). Optional.
        intervene: HG-DAgger's gate, ``intervene(observation) -> bool``: whether the expert
            judges the state unsafe and takes over.
        index: the worker's number (seeds its randomness and names it, as the Rust worker).
        name: the worker's name in the server's logs; ``python-{index}`` by default.
        batch_steps: steps per batch (at most the server's ``max_batch_steps``).
        horizon: the longest episode; by default the environment's ``max_episode_steps``,
            or unbounded.
        on_episode: called with each :class:`EpisodeRecord` as it ends.
        verbose: print a line per episode.
        evaluation_episodes: evaluation episodes (beta = 0, the learner alone) to run for each
            new policy version and report, for runs whose validation comes from the workers.
            ``None`` (the default): the run's own ``evaluation_episodes`` when the workers
            evaluate it, none when the server does; ``0``: never. The server counts a
            version's first ``evaluation_episodes`` (of its spec) distinct seeds; a worker
            skips a version whose evaluation is already complete. The episodes the server's
            race for the best version asks for are run on the seeds it names, whatever
            ``evaluation_seeds`` says.
        evaluation_seeds: the seeds of a version's evaluation episodes: a sequence (its first
            ``evaluation_episodes``), or ``seed(k) -> int`` for episode ``k``. By default the
            server's own evaluation seeds (:func:`evaluation_seed`), the same for every version
            and every worker, so versions are compared on the same starts and workers that
            report the same episode store it once.
        evaluation_metrics: ``evaluation_metrics(env, record) -> {name: value}``: named
            measures of an evaluation episode (e.g. ``crashes``, ``success``), called when it
            ends with the environment in its final state and the :class:`EvaluationRecord`
            (its return, steps, and every step's ``info``). A run may rank its versions by
            one of them (``validation.metric``).
        seeds: the seeds of the training episodes: a sequence (episode ``k``, counted from 1,
            resets with ``seeds[(k - 1) % len(seeds)]``) or ``seed(k) -> int | None`` (``None``
            resets unseeded, continuing the environment's own generator). By default the Rust
            worker's seeds, from the run's seed and ``index``.
        frames: send a picture with every step that waits for a label (human or webhook
            runs): ``env.render()``, which must give an rgb_array (make the environment with
            ``render_mode="rgb_array"``), encoded once as PNG. The labeling page shows it with
            the frames before it in the episode. Pixel runs (a CNN learner) need none: the
            page is shown their image observations. On a live run, the picture sent with
            each live frame to the ``/live`` console.
        live: stream live (runs with a ``live`` spec; see :mod:`apprentice_client.live`): the
            worker steps at the run's ``live.frames_per_second``, sends its newest frame, the
            learner's proposal and uncertainty to the ``/live`` console, and obeys its control
            stream: while a person holds it each step executes the person's newest action,
            stored as its label with the takeover's segment; the learner's own steps are
            stored unaggregated. No expert is needed (the person is the expert).

    The expert's calling convention:

    - At step ``t`` the worker holds ``observation``, the one ``reset`` or the previous
      ``step`` returned. It asks the learner first, then the run's rollout rule (the beta coin,
      or the :class:`Gate`), then the expert, with ``expert(observation)``, and only then calls
      ``env.step`` with the action that executes. So the expert is always called *before*
      ``env.step``, with the environment still in the state ``observation`` shows.
    - The expert is asked only where its answer is used: when its action executes, and when
      the step is aggregated into D and labeled here (every step of BC and DAgger, whoever
      acts: DAgger labels the states the learner visits; HG-DAgger's takeover steps;
      query-efficient's asked steps; Forward Training's block). It is never asked in
      evaluation episodes, nor where labels come from people or a webhook.
    - A privileged expert (a planner that reads the simulator's true state rather than the
      observation) reads the environment object you passed, which it closes over:
      ``Worker(client, run_id, env, lambda obs: planner(env.unwrapped.state))``. Since it is
      called before ``env.step``, what it reads is the state of this step. The observation it
      gets is the flattened one the learner sees (after your wrappers); the learner never
      sees what the expert reads.
    - Its answer is checked against the action space (an index in range, or ``k`` values),
      and DART's executed action is the expert's with the fitted noise added (the label stays
      the clean action).
    """

    def __init__(
        self,
        client: Client,
        run_id: str,
        env: Any,
        expert: Expert | None,
        *,
        simulator_state: Callable[[Any], Sequence[float]] | None = None,
        intervene: Callable[[np.ndarray], bool] | None = None,
        index: int = 0,
        name: str | None = None,
        batch_steps: int = DEFAULT_BATCH_STEPS,
        horizon: int | None = None,
        on_episode: Callable[[EpisodeRecord], None] | None = None,
        verbose: bool = False,
        evaluation_episodes: int | None = None,
        evaluation_seeds: Sequence[int] | Callable[[int], int] | None = None,
        evaluation_metrics: Callable[[Any, EvaluationRecord], Mapping[str, float]] | None = None,
        seeds: Sequence[int | None] | Callable[[int], int | None] | None = None,
        frames: bool = False,
        live: bool = False,
    ) -> None:
        self.client = client
        self.run_id = run_id
        self.env = env
        self.expert = expert
        self.simulator_state = simulator_state
        self.intervene = intervene
        self.index = index
        self.name = name or f"python-{index}"
        self.batch_steps = batch_steps
        spec = getattr(env, "spec", None)
        self.horizon = horizon if horizon is not None else getattr(spec, "max_episode_steps", None)
        self.on_episode = on_episode
        self.verbose = verbose
        if evaluation_episodes is not None and evaluation_episodes < 0:
            raise ValueError(f"evaluation_episodes: {evaluation_episodes} is below 0")
        self.evaluation_episodes = evaluation_episodes
        self.evaluation_seeds = evaluation_seeds
        self.evaluation_metrics = evaluation_metrics
        if seeds is not None and not callable(seeds) and len(seeds) == 0:
            raise ValueError("seeds: an empty sequence; give at least one seed, or None for the default")
        self.seeds = seeds
        self.frames = frames
        self.live = live
        self._next_tick = 0.0
        self.stats = WorkerStats()
        self._stop = threading.Event()
        # Versions this worker has evaluated (or found evaluated by others).
        self._evaluated: set[int] = set()

    def stop(self) -> None:
        """Asks :meth:`run` to return after the current episode (from another thread)."""
        self._stop.set()

    # -- helpers --------------------------------------------------------------------------

    def _retrying(
        self,
        what: str,
        fn: Callable[[], _T],
        codes: Collection[grpc.StatusCode] = RETRYABLE_CODES,
        attempts: int = 40,
    ) -> _T:
        delay = BACKOFF_START
        for attempt in itertools.count(1):
            try:
                return fn()
            except ApprenticeError as error:
                if error.code not in codes or attempt >= attempts:
                    raise
                time.sleep(delay)
                delay = min(delay * 2, BACKOFF_MAX)
        raise AssertionError(what)

    def _would_intervene(self, observation: np.ndarray) -> bool:
        """HG-DAgger's gate in this state: ``intervene(observation)``."""
        if self.intervene is None:
            raise ValueError("HG-DAgger's expert takes over by its own rule: pass intervene(observation) -> bool")
        return self.intervene(observation)

    def _fetch(self, version: int) -> LocalPolicy:
        return self._retrying(f"policy {version}", lambda: self.client.get_policy(self.run_id, version))

    def _wait_for_next_version(self, acting: _Acting, spec: pb.RunSpec, timeout: float | None = None) -> bool:
        """Blocks on ``WatchPolicy`` until a version newer than the one acting is published (or
        for at most ``timeout`` seconds); whether one was."""
        delay = BACKOFF_START
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            request = policies_pb2.WatchPolicyRequest(
                run_id=self.run_id, after_version=acting.version, include_weights=True
            )
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            stream = self.client.policies.WatchPolicy(request, metadata=self.client._call_metadata, timeout=left)
            try:
                for update in stream:
                    acting.completed = update.status == pb.RUN_STATUS_COMPLETED
                    acting.collecting = not acting.completed
                    acting.version = update.version
                    acting.beta = update.beta
                    if not update.HasField("policy"):
                        raise ApprenticeError(grpc.StatusCode.INTERNAL, "the update carried no weights")
                    acting.policy = LocalPolicy.from_proto(update.policy)
                    acting.credit = _Credit.full(spec)
                    return True
                # The stream ends without an update only when the run is finished: complete,
                # or cancelled.
                run = self._retrying("get run", lambda: self.client.get_run(self.run_id))
                acting.cancelled = run.status == pb.RUN_STATUS_CANCELLED
                acting.completed = not acting.cancelled
                return True
            except grpc.RpcError as error:
                if deadline is not None and error.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                    return False
                if not _retryable(error):
                    raise from_rpc_error(error, "Policies.WatchPolicy") from None
                time.sleep(delay)
                delay = min(delay * 2, BACKOFF_MAX)
            finally:
                stream.cancel()

    @staticmethod
    def _observe(acks: Sequence[rollouts_pb2.BatchAck], acting: _Acting, in_flight: int = 0) -> None:
        """Takes in what the last ack says; ``in_flight``: the steps sent since that count."""
        if acks:
            ack = acks[-1]
            if ack.policy_version > acting.version:
                acting.version = ack.policy_version
                acting.beta = ack.beta
            acting.collecting = ack.collecting
            acting.completed = ack.run_completed
            acting.cancelled = ack.run_cancelled
            acting.requests = list(ack.evaluation_requests)
            if ack.HasField("wants"):
                acting.credit = _Credit.of(ack.wants, in_flight)

    @staticmethod
    def _counts(step: rollouts_pb2.Step, labels_later: bool) -> bool:
        """Whether a step counts toward the step quota if it joins D: a labeled step where the
        workers label, a step of D where labels come later."""
        if labels_later:
            return not step.HasField("aggregate") or step.aggregate
        return step.HasField("expert_label")

    def _observation(self, obs: Any, dim: int) -> np.ndarray:
        """The observation flattened: uint8 as it is (pixels of a uint8 ``Box``, sent as
        bytes and read as ``b / 255`` by the server and by local inference), anything else as
        float32. A frame stack (gymnasium's ``FrameStackObservation``) flattens oldest frame
        first, the layout the CNN reads."""
        raw = np.asarray(obs)
        x = raw.ravel() if raw.dtype == np.uint8 else raw.astype(np.float32).ravel()
        if x.size != dim:
            raise ValueError(
                f"the environment's observation has {x.size} values, but run {self.run_id} "
                f"declares observation_dim {dim}"
            )
        return x

    def _to_action(self, action: Any, space: pb.ActionSpace, who: str) -> int | np.ndarray:
        if space.WhichOneof("kind") == "multi_discrete":
            nvec = list(space.multi_discrete.nvec)
            indices = np.asarray(action).astype(np.int64).ravel()
            if indices.size != len(nvec):
                raise ValueError(f"the {who}'s action has {indices.size} indices, the run's action space {len(nvec)}")
            for k, (index, n) in enumerate(zip(indices.tolist(), nvec, strict=True)):
                if not 0 <= index < n:
                    raise ValueError(f"the {who} chose {index} for component {k}, outside 0..{n - 1}")
            return indices
        if space.WhichOneof("kind") == "discrete":
            index = int(np.asarray(action).item())
            if not 0 <= index < space.discrete.n:
                raise ValueError(f"the {who} chose action {index}, outside 0..{space.discrete.n - 1}")
            return index
        values = np.asarray(action, dtype=np.float32).ravel()
        k = len(space.continuous.low)
        if values.size != k:
            raise ValueError(f"the {who}'s action has {values.size} values, the run's action space {k}")
        return values

    def _env_action(self, action: int | np.ndarray) -> Any:
        if isinstance(action, int):
            return action
        shape = getattr(getattr(self.env, "action_space", None), "shape", None)
        return action.reshape(shape) if shape else action

    @staticmethod
    def _action_proto(action: int | np.ndarray) -> pb.Action:
        if isinstance(action, int):
            return pb.Action(index=action)
        if action.dtype.kind in "iu":
            # A multi-discrete action (`_to_action` gives continuous values as float32).
            return pb.Action(indices=action.tolist())
        return pb.Action(values=action.tolist())

    def _training_seed(self, run_seed: int, episode: int) -> int | None:
        """The seed training episode ``episode`` (from 1) is reset with."""
        seeds = self.seeds
        if seeds is None:
            return _episode_seed(run_seed, self.index, episode)
        seed = seeds(episode) if callable(seeds) else seeds[(episode - 1) % len(seeds)]
        return None if seed is None else int(seed)

    # -- evaluation -----------------------------------------------------------------------

    def _evaluations_per_version(self, run: pb.Run) -> tuple[int, int]:
        """(episodes this worker runs per version, episodes the server counts per version)."""
        spec = run.spec
        has_env = spec.HasField("environment") and bool(spec.environment.name)
        source = spec.validation.source
        server_evaluates = source == pb.VALIDATION_SOURCE_SERVER or (
            source == pb.VALIDATION_SOURCE_UNSPECIFIED and has_env
        )
        # Unset: 5 with a built-in environment, none without (as the server reads it).
        default = 5 if has_env else 0
        counted = spec.evaluation_episodes if spec.HasField("evaluation_episodes") else default
        if self.evaluation_episodes is None:
            return (0 if server_evaluates else counted), counted
        if self.evaluation_episodes == 0:
            return 0, counted
        if server_evaluates:
            raise ValueError(
                f"run {self.run_id} is evaluated by the server on its built-in environment; "
                "workers report evaluations only where its validation.source is workers"
            )
        if counted == 0:
            raise ValueError(
                f"run {self.run_id}'s spec counts no evaluation episodes; create it with "
                "evaluation_episodes set to score its versions"
            )
        return self.evaluation_episodes, counted

    def _evaluation_seeds(self, run_seed: int, n: int) -> list[int]:
        seeds = self.evaluation_seeds
        if seeds is None:
            return [evaluation_seed(run_seed, k) for k in range(n)]
        if callable(seeds):
            return [int(seeds(k)) for k in range(n)]
        chosen = [int(s) for s in list(seeds)[:n]]
        if len(chosen) < n:
            raise ValueError(f"evaluation_seeds: {len(chosen)} seeds for {n} evaluation episodes")
        return chosen

    def _evaluation_episode(self, policy: LocalPolicy, seed: int, dim: int) -> EvaluationRecord:
        """One episode of the learner alone from ``reset(seed=seed)``."""
        record = EvaluationRecord(version=policy.version, seed=seed)
        rng = np.random.default_rng(seed)
        obs, _ = self.env.reset(seed=seed)
        observation = self._observation(obs, dim)
        for t in itertools.count():
            if self.horizon is not None and t >= self.horizon:
                break
            action = policy.act(observation, t=t, draw=float(rng.random()))
            next_obs, reward, terminated, truncated, info = self.env.step(self._env_action(action))
            record.steps += 1
            record.total_return += float(reward)
            record.infos.append(dict(info) if isinstance(info, Mapping) else {})
            if terminated or truncated:
                record.terminated, record.truncated = bool(terminated), bool(truncated)
                break
            observation = self._observation(next_obs, dim)
        if self.evaluation_metrics is not None:
            record.metrics = {str(k): float(v) for k, v in self.evaluation_metrics(self.env, record).items()}
        return record

    def _evaluation_records(self, policy: LocalPolicy, seeds: Sequence[int], dim: int) -> list[EvaluationRecord]:
        """One evaluation episode per seed, one after the other."""
        return [self._evaluation_episode(policy, seed, dim) for seed in seeds]

    def _evaluate(self, acting: _Acting, run: pb.Run, session_id: str, n: int, counted: int) -> None:
        """Runs and reports the acting version's evaluation episodes, once per version; then the
        episodes the race for the best version asks for (in the report's answer, or in the acks
        since), until it asks for none."""
        if n == 0:
            return
        requests, acting.requests = acting.requests, []
        response = self._evaluate_version(acting, run, session_id, n, counted)
        if response is not None:
            requests = list(response.evaluation_requests)
        while requests:
            request = requests[0]
            version = request.policy_version
            policy = acting.policy if acting.policy.version == version else self._fetch(version)
            records = self._evaluation_records(policy, [int(s) for s in request.seeds], run.spec.observation_dim)
            episodes = [EvaluationEpisode(r.seed, r.total_return, max(1, r.steps), r.metrics) for r in records]
            answer = self._retrying(
                f"report the evaluation of version {version}",
                functools.partial(self.client.report_evaluation, session_id, version, episodes),
            )
            self.stats.evaluations.extend(records)
            self.stats.reports[version] = answer
            if self.verbose:
                print(
                    f"[{self.name}] raced version {version} on {len(records)} more episodes; "
                    f"best version {answer.best_version}",
                    flush=True,
                )
            # A report that stored nothing (another worker ran the same seeds) leaves the race
            # where it was: what it asks for next comes with the acks.
            if answer.stored == 0:
                break
            requests = list(answer.evaluation_requests)

    def _evaluate_version(
        self, acting: _Acting, run: pb.Run, session_id: str, n: int, counted: int
    ) -> rollouts_pb2.ReportEvaluationResponse | None:
        """The acting version's own evaluation episodes, run and reported once per version
        (``None`` when there was nothing to report)."""
        version = acting.version
        if version < 2 or version in self._evaluated:
            return None
        self._evaluated.add(version)
        current = self._retrying("get run", lambda: self.client.get_run(self.run_id))
        done = next((s.evaluation.episodes for s in current.iterations if s.policy_version == version), 0)
        if done >= counted:
            return None
        if acting.policy.version != version:
            acting.policy = self._fetch(version)
        seeds = self._evaluation_seeds(run.spec.seed, n)
        records = self._evaluation_records(acting.policy, seeds, run.spec.observation_dim)
        episodes = [EvaluationEpisode(r.seed, r.total_return, max(1, r.steps), r.metrics) for r in records]
        response = self._retrying(
            f"report the evaluation of version {version}",
            lambda: self.client.report_evaluation(session_id, version, episodes),
        )
        self.stats.evaluations.extend(records)
        self.stats.reports[version] = response
        if self.verbose:
            mean = float(np.mean([r.total_return for r in records]))
            print(
                f"[{self.name}] evaluated version {version}: mean return {mean:.1f} over {n} episodes; "
                f"best version {response.best_version}",
                flush=True,
            )
        return response

    # -- one step ---------------------------------------------------------------------------

    def _choose(
        self,
        spec: pb.RunSpec,
        acting: _Acting,
        gate: Gate,
        rng: np.random.Generator,
        observation: np.ndarray,
        t: int,
        *,
        expert: Callable[[np.ndarray], Any] | None,
        would_intervene: Callable[[], bool],
        simulator_state: Callable[[], Sequence[float]] | None,
    ) -> _Choice:
        """Step ``t``'s choices in ``observation``: the learner's proposal, the rollout rule's
        decision, the expert's action where it is used (before the step, see the class docs),
        what executes, the label and the privileged state sent with the step."""
        space = spec.action_space
        labels_later = spec.labeling.expert in (pb.EXPERT_KIND_HUMAN, pb.EXPERT_KIND_WEBHOOK)
        learner_action = acting.policy.act(observation, t=t, draw=float(rng.random()))
        decision = gate.decide(t, rng, would_intervene, functools.partial(acting.policy.disagreement, observation))
        needs_expert = decision.expert_executes or (decision.aggregate and not labels_later)
        expert_action = (
            self._to_action(expert(observation), space, "expert") if needs_expert and expert is not None else None
        )
        if decision.expert_executes:
            if expert_action is None:
                raise ValueError("the gate gave the expert control, but the worker has no expert")
            executed = expert_action
            if spec.algorithm == pb.ALGORITHM_DART:
                executed = self._to_action(acting.policy.perturb_expert(expert_action, rng), space, "noise")
        else:
            executed = learner_action
        label = None
        state: list[float] = []
        if decision.aggregate and not labels_later:
            label = expert_action
        elif ((decision.aggregate and labels_later) or spec.algorithm in _INVERSE_RL) and simulator_state is not None:
            state = np.asarray(simulator_state(), dtype=np.float32).ravel().tolist()
        # Rendered before env.step, like the observation: the picture of the state to label.
        frame = render_frame(self.env) if self.frames and labels_later and decision.aggregate else None
        return _Choice(learner_action, decision, executed, label, state, frame)

    def _choose_live(
        self,
        link: LiveLink,
        acting: _Acting,
        rng: np.random.Generator,
        observation: np.ndarray,
        episode: int,
        t: int,
        record: EpisodeRecord,
    ) -> _Choice | None:
        """A live step's choices, at the run's rate: the learner proposes, :meth:`LiveLink.decide`
        says who acts, the frame goes to the console; while the worker pauses (a late action
        under pause, help asked for) it keeps sending frames and takes no step. ``None`` once
        :meth:`stop` was called."""
        while not self._stop.is_set():
            now = time.monotonic()
            if self._next_tick > now:
                time.sleep(self._next_tick - now)
            self._next_tick = max(self._next_tick + link.period, time.monotonic())
            learner_action = acting.policy.act(observation, t=t, draw=float(rng.random()))
            unsure = uncertainty(acting.policy, observation, t)
            who = link.decide(unsure)
            frame = rollouts_pb2.LiveFrame(
                episode=episode,
                t=t,
                learner_action=self._action_proto(learner_action),
                uncertainty=unsure,
                help=who == HELP,
                episode_return=record.total_reward,
            )
            if observation.dtype != np.uint8:
                frame.observation.extend(observation[:1024].tolist())
            if self.frames:
                frame.frame.CopyFrom(render_frame(self.env))
            link.send_frame(frame)
            if who in (WAIT, HELP):
                continue
            if who == LEARNER:
                return _Choice(learner_action, Decision(False, False, False, False), learner_action, None, [])
            assert not isinstance(who, str)
            return _Choice(
                learner_action, Decision(True, True, who.takeover, False), who.action, who.action, [], None, who.segment
            )
        return None

    # -- the loop -------------------------------------------------------------------------

    def run(self, max_episodes: int | None = None) -> WorkerStats:
        """Collects until the run completes or is cancelled (or ``max_episodes`` episodes, or
        :meth:`stop`); ``stats.completed`` and ``stats.cancelled`` say which.

        Returns the :class:`WorkerStats`. Raises :class:`~apprentice_client.ApprenticeError`
        when the server refuses the data (the message names the field) or stays unreachable.
        """
        opened = self._retrying(
            "open session",
            lambda: self.client.open_session(self.run_id, worker=self.name),
            codes={grpc.StatusCode.UNAVAILABLE},
            attempts=30,
        )
        run = opened.run
        spec = run.spec
        dim = spec.observation_dim
        labels_later = spec.labeling.expert in (pb.EXPERT_KIND_HUMAN, pb.EXPERT_KIND_WEBHOOK)
        if self.live != spec.HasField("live"):
            raise ValueError(
                f"live={self.live}: run {self.run_id} "
                + ("has no live spec; create it with one" if self.live else "is live: pass live=True")
            )
        if self.expert is None and not (labels_later or spec.algorithm in _FROM_DATASETS or self.live):
            raise ValueError(f"run {self.run_id}'s workers label every step: pass an expert(observation) -> action")
        if spec.algorithm == pb.ALGORITHM_HG_DAGGER and self.intervene is None and not self.live:
            raise ValueError("HG-DAgger's expert takes over by its own rule: pass intervene(observation) -> bool")
        if self.frames and not labels_later and not self.live:
            raise ValueError(
                f"frames=True: run {self.run_id}'s workers label every step; frames are for human or webhook runs"
            )
        batch_steps = max(1, min(self.batch_steps, opened.max_batch_steps or self.batch_steps))
        acting = _Acting(
            version=opened.policy_version,
            beta=opened.beta,
            policy=self._fetch(opened.policy_version),
            completed=run.status == pb.RUN_STATUS_COMPLETED,
            cancelled=run.status == pb.RUN_STATUS_CANCELLED,
            credit=_Credit.of(opened.wants, 0) if opened.HasField("wants") else _Credit.full(spec),
            requests=list(opened.evaluation_requests),
        )
        uplink = Uplink(self.client, self.run_id, opened.session_id)
        uplink.connect()
        link = (
            LiveLink(self.client, opened.session_id, self.name, functools.partial(_from_proto, spec.action_space))
            if self.live
            else None
        )
        rng = np.random.default_rng(spec.seed ^ (0xA5A5_0000 + self.index))
        gate = Gate(spec, acting.version, acting.beta)
        gate_version = acting.version
        episode = 0
        stats = self.stats
        evaluations, counted = self._evaluations_per_version(run)
        try:
            while not self._stop.is_set():
                if acting.cancelled:
                    break
                # Each new version is scored before it collects (and the last one when the run
                # completes).
                self._evaluate(acting, run, uplink.session_id, evaluations, counted)
                if acting.completed:
                    break
                if max_episodes is not None and stats.episodes >= max_episodes:
                    break
                if not acting.collecting:
                    self._wait_for_next_version(acting, spec)
                    continue
                if not acting.credit.episode_wanted() and self._wait_for_next_version(acting, spec, STALL):
                    # The episodes under way elsewhere were enough; after STALL seconds
                    # without a version the worker rolls out anyway.
                    continue
                episode += 1
                seed = self._training_seed(spec.seed, episode)
                obs, _ = self.env.reset(seed=seed)
                observation = self._observation(obs, dim)
                version_at_start = acting.version
                if not stats.versions or stats.versions[-1] != acting.version:
                    stats.versions.append(acting.version)
                if gate_version != acting.version:
                    gate = Gate(spec, acting.version, acting.beta)
                    gate_version = acting.version
                gate.start_episode()
                batch: list[rollouts_pb2.Step] = []
                batch_counted = 0
                record = EpisodeRecord(episode, acting.version, acting.beta, 0, 0.0, 0, 0, False, seed)
                for t in itertools.count():
                    if self.horizon is not None and t >= self.horizon:
                        break
                    if link is not None:
                        live_choice = self._choose_live(link, acting, rng, observation, episode, t, record)
                        if live_choice is None:
                            break
                        choice = live_choice
                    else:
                        choice = self._choose(
                            spec,
                            acting,
                            gate,
                            rng,
                            observation,
                            t,
                            expert=self.expert,
                            would_intervene=functools.partial(self._would_intervene, observation),
                            simulator_state=None
                            if self.simulator_state is None
                            else functools.partial(self.simulator_state, self.env),
                        )
                    decision = choice.decision
                    next_obs, reward, terminated, truncated, _ = self.env.step(self._env_action(choice.executed))
                    done = bool(
                        terminated or truncated or (self.horizon is not None and t + 1 >= self.horizon) or decision.last
                    )
                    step = choice.message(episode, t, observation, float(reward), done, acting)
                    batch.append(step)
                    if self._counts(step, labels_later):
                        batch_counted += 1
                        acting.credit.spend(1)
                    record.steps += 1
                    record.total_reward += float(reward)
                    record.expert_steps += int(decision.expert_executes)
                    record.aggregated_steps += int(decision.aggregate)
                    if not done:
                        observation = self._observation(next_obs, dim)
                    if len(batch) >= batch_steps or done or acting.credit.steps_spent():
                        stats.steps += len(batch)
                        stats.batches += 1
                        acks = uplink.send(batch, batch_counted)
                        self._observe(acks, acting, uplink.unacked_counted())
                        batch, batch_counted = [], 0
                    if done:
                        record.finished = True
                        break
                    if acting.version != version_at_start or not acting.collecting or acting.credit.steps_spent():
                        # A new version is out, the iteration has its data, or the steps it
                        # still wants are sent: this episode's remaining steps would be surplus.
                        break
                if batch:
                    stats.steps += len(batch)
                    stats.batches += 1
                    self._observe(uplink.send(batch, batch_counted), acting, uplink.unacked_counted())
                # Every episode ends committed, so the server's quota sees whole episodes.
                self._observe(uplink.flush(), acting)
                stats.episodes += 1
                stats.records.append(record)
                if self.on_episode is not None:
                    self.on_episode(record)
                if self.verbose:
                    print(
                        f"[{self.name}] episode {episode}: version {record.version} beta {record.beta:.2f} "
                        f"steps {record.steps} return {record.total_reward:.1f}",
                        flush=True,
                    )
                if acting.version != version_at_start and not acting.completed:
                    acting.policy = self._fetch(acting.version)
        finally:
            stats.resent_batches += uplink.resent
            stats.reconnects += uplink.reconnects
            uplink.close()
            if link is not None:
                link.close()
        stats.completed = acting.completed
        stats.cancelled = acting.cancelled
        return stats
