"""A rollout worker over a gymnasium vector environment: several copies of the simulator
stepping together in one process (``gymnasium.vector.SyncVectorEnv`` or ``AsyncVectorEnv``,
e.g. from ``gymnasium.make_vec``).

Each sub-environment is a *lane* with a session and an uplink of its own, since a session's
episodes must follow one another; the lanes share the policy version, and one ``step`` call
advances all of them. The learner, the rollout rule (the beta coin or the algorithm's gate)
and the expert are asked per lane, as the single :class:`~apprentice_client.Worker` asks them
per step. When a lane's episode ends, that lane alone is reset, with the next seed (through
``reset(seed=..., options={"reset_mask": ...})``, so any autoreset mode works, and the seeds
are yours); when a new version is out or the iteration has its data, every lane's episode is
cut, everything sent is waited for, and the next round starts under the new version.

The lanes share what the iteration still wants (``wants``, less what every lane has sent
since): under a step quota the round ends the moment the steps wanted are out; under an
episode quota a lane starts an episode only while more are wanted, and otherwise idles (its
sub-environment steps along unrecorded, the expert never asked) until the round ends.

Start an ``AsyncVectorEnv``'s processes with ``context="spawn"`` (or ``"forkserver"``) once a
:class:`~apprentice_client.Client` exists: a fork copies the gRPC threads' locks in whatever
state they are in at that moment.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np

from ._proto import rollouts_pb2
from ._proto import types_pb2 as pb
from .client import Client
from .policy import LocalPolicy
from .worker import (
    _FROM_DATASETS,
    DEFAULT_BATCH_STEPS,
    STALL,
    EpisodeRecord,
    EvaluationRecord,
    Gate,
    Uplink,
    Worker,
    WorkerStats,
    _Acting,
    _Choice,
    _Credit,
)

__all__ = ["VectorWorker"]

#: ``expert(observation, i) -> action`` for sub-environment ``i``.
VectorExpert = Callable[[np.ndarray, int], Any]


def _sub_info(infos: Mapping[str, Any], i: int) -> dict[str, Any]:
    """Sub-environment ``i``'s ``info`` out of a vector environment's batched infos (each key an
    array over the sub-environments, with a ``_key`` mask of those that set it)."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if key.startswith("_"):
            continue
        mask = infos.get(f"_{key}")
        if mask is not None and not bool(np.asarray(mask)[i]):
            continue
        if isinstance(value, Mapping):
            out[key] = _sub_info(value, i)
        else:
            try:
                out[key] = value[i]
            except (TypeError, IndexError, KeyError):
                out[key] = value
    return out


@dataclass
class _Lane:
    """One sub-environment's stream of episodes under its own session."""

    index: int
    uplink: Uplink
    gate: Gate
    gate_version: int
    #: The session's episode number (episodes of a session follow one another).
    episode: int = 0
    t: int = 0
    observation: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    batch: list[rollouts_pb2.Step] = field(default_factory=list)
    #: The steps of ``batch`` that count toward the quota.
    counted: int = 0
    #: The episode under way; ``None`` while the lane idles.
    record: EpisodeRecord | None = None


@dataclass
class _Evaluating:
    """A lane's evaluation episode in progress."""

    position: int
    record: EvaluationRecord
    rng: np.random.Generator


class VectorWorker(Worker):
    """Rolls out a run's policy in a gymnasium vector environment, one lane (and one session)
    per sub-environment.

    Args:
        client, run_id: as for :class:`~apprentice_client.Worker`.
        env: a gymnasium vector environment (``num_envs``, ``reset(seed=[...], options=
            {"reset_mask": mask})``, batched ``step``), gymnasium 1.1 or newer; its
            sub-environments' flattened observations have the run's ``observation_dim`` values.
        expert: ``expert(observation, i) -> action`` for sub-environment ``i``, called as the
            single worker calls its expert: before ``step``, where its answer is used. A
            privileged expert reads the sub-environment itself, e.g. ``env.envs[i].unwrapped``
            of a ``SyncVectorEnv`` (an ``AsyncVectorEnv``'s live in other processes).
        simulator_state: ``simulator_state(env, i) -> floats``, the privileged state of
            sub-environment ``i`` sent with the steps others label.
        intervene: HG-DAgger's ``intervene(observation, i) -> bool``.
        seeds: the training episodes' seeds, as for the single worker; episode ``k`` is the
            ``k``-th this worker starts, on whichever lane.
        evaluation_metrics: ``evaluation_metrics(env, record) -> {name: value}``;
            ``record.env_index`` names the sub-environment it ran on.

    The other options are the single worker's. ``run(max_episodes)`` may end a few episodes
    past ``max_episodes``: the lanes' episodes in progress are cut and counted.
    """

    def __init__(
        self,
        client: Client,
        run_id: str,
        env: Any,
        expert: VectorExpert | None,
        *,
        simulator_state: Callable[[Any, int], Sequence[float]] | None = None,
        intervene: Callable[[np.ndarray, int], bool] | None = None,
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
    ) -> None:
        num_envs = getattr(env, "num_envs", None)
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError("env: a vector environment with num_envs >= 1 (gymnasium.make_vec, SyncVectorEnv)")
        super().__init__(
            client,
            run_id,
            env,
            None,
            index=index,
            name=name,
            batch_steps=batch_steps,
            horizon=horizon,
            on_episode=on_episode,
            verbose=verbose,
            evaluation_episodes=evaluation_episodes,
            evaluation_seeds=evaluation_seeds,
            evaluation_metrics=evaluation_metrics,
            seeds=seeds,
        )
        self.num_envs = num_envs
        self.vector_expert = expert
        self.vector_simulator_state = simulator_state
        self.vector_intervene = intervene
        single = getattr(env, "single_action_space", None)
        self._single_shape: tuple[int, ...] | None = getattr(single, "shape", None) or None
        self._episodes_started = 0

    # -- the vector environment -------------------------------------------------------------

    def _env_actions(self, actions: Sequence[int | np.ndarray]) -> np.ndarray:
        if all(isinstance(a, int) for a in actions):
            return np.asarray(actions, dtype=np.int64)
        shape = self._single_shape
        return np.stack([np.asarray(a).reshape(shape) if shape else np.asarray(a) for a in actions])

    def _reset(self, seeds: Sequence[int | None], mask: np.ndarray) -> Any:
        """Resets the sub-environments in ``mask`` (sub-environment ``i`` with ``seeds[i]``);
        returns every sub-environment's observation."""
        obs, _ = self.env.reset(seed=list(seeds), options={"reset_mask": mask})
        return obs

    def _would_intervene_in(self, observation: np.ndarray, i: int) -> bool:
        if self.vector_intervene is None:
            raise ValueError("HG-DAgger's expert takes over by its own rule: pass intervene(observation, i) -> bool")
        return self.vector_intervene(observation, i)

    # -- evaluation -------------------------------------------------------------------------

    def _evaluation_records(self, policy: LocalPolicy, seeds: Sequence[int], dim: int) -> list[EvaluationRecord]:
        """The seeds' episodes on the lanes side by side: each lane takes the next seed when
        its episode ends; lanes without one step along unrecorded until all are done."""
        n = self.num_envs
        pending = list(enumerate(seeds))
        results: dict[int, EvaluationRecord] = {}
        lanes: list[_Evaluating | None] = [None] * n

        def assign(i: int) -> int | None:
            if not pending:
                lanes[i] = None
                return None
            position, seed = pending.pop(0)
            lanes[i] = _Evaluating(
                position, EvaluationRecord(version=policy.version, seed=seed, env_index=i), np.random.default_rng(seed)
            )
            return seed

        obs = self._reset([assign(i) for i in range(n)], np.ones(n, dtype=np.bool_))
        while any(lane is not None for lane in lanes):
            actions = []
            for i, lane in enumerate(lanes):
                observation = self._observation(obs[i], dim)
                if lane is None:
                    actions.append(policy.act(observation))
                else:
                    actions.append(policy.act(observation, t=lane.record.steps, draw=float(lane.rng.random())))
            next_obs, rewards, terminations, truncations, infos = self.env.step(self._env_actions(actions))
            reset = np.zeros(n, dtype=np.bool_)
            seeds_now: list[int | None] = [None] * n
            for i, lane in enumerate(lanes):
                ended = bool(terminations[i] or truncations[i])
                if lane is not None:
                    record = lane.record
                    record.steps += 1
                    record.total_return += float(rewards[i])
                    record.infos.append(_sub_info(infos, i))
                    if self.horizon is not None and record.steps >= self.horizon:
                        ended = True
                    if ended:
                        record.terminated, record.truncated = bool(terminations[i]), bool(truncations[i])
                        if self.evaluation_metrics is not None:
                            record.metrics = {
                                str(k): float(v) for k, v in self.evaluation_metrics(self.env, record).items()
                            }
                        results[lane.position] = record
                        seeds_now[i] = assign(i)
                if ended:
                    reset[i] = True
            obs = self._reset(seeds_now, reset) if reset.any() else next_obs
        return [results[k] for k in range(len(seeds))]

    # -- the loop ---------------------------------------------------------------------------

    def _begin(self, lane: _Lane, acting: _Acting, spec: pb.RunSpec) -> int | None:
        """Begins a lane's next episode, counted against the episodes wanted; returns its seed."""
        if acting.credit.episodes is not None:
            acting.credit.episodes -= 1
        return self._start_episode(lane, acting, spec)

    @staticmethod
    def _idle(lane: _Lane) -> None:
        """The lane rolls out nothing until the round ends (its sub-environment is reset
        unseeded and stepped along)."""
        lane.record = None
        lane.t = 0
        return None

    def _start_episode(self, lane: _Lane, acting: _Acting, spec: pb.RunSpec) -> int | None:
        """Begins a lane's next episode under the acting version; returns its seed."""
        self._episodes_started += 1
        seed = self._training_seed(spec.seed, self._episodes_started)
        lane.episode += 1
        lane.t = 0
        if lane.gate_version != acting.version:
            lane.gate = Gate(spec, acting.version, acting.beta)
            lane.gate_version = acting.version
        lane.gate.start_episode()
        lane.batch = []
        lane.record = EpisodeRecord(lane.episode, acting.version, acting.beta, 0, 0.0, 0, 0, False, seed, lane.index)
        return seed

    def _send(self, lane: _Lane, acting: _Acting, lanes: list[_Lane]) -> None:
        if lane.batch:
            self.stats.steps += len(lane.batch)
            self.stats.batches += 1
            acks = lane.uplink.send(lane.batch, lane.counted)
            lane.batch, lane.counted = [], 0
            self._observe_lanes(acks, acting, lanes)

    def _observe_lanes(self, acks: list[rollouts_pb2.BatchAck], acting: _Acting, lanes: list[_Lane]) -> None:
        """Takes in a lane's acks: the credit less what every lane has in flight or unsent."""
        in_flight = sum(lane.uplink.unacked_counted() + lane.counted for lane in lanes)
        self._observe(acks, acting, in_flight)

    @staticmethod
    def _lanes_wanted(acting: _Acting, n: int) -> int:
        """How many lanes start an episode at a round's start."""
        credit = acting.credit
        if credit.episodes is None:
            return n
        if credit.episodes > 0:
            return min(n, credit.episodes)
        return 1 if credit.episode_wanted() else 0

    def _end_episode(self, lane: _Lane, finished: bool) -> None:
        record = lane.record
        if record is None:
            return
        record.finished = finished
        lane.record = None
        self.stats.episodes += 1
        self.stats.records.append(record)
        if self.on_episode is not None:
            self.on_episode(record)
        if self.verbose:
            print(
                f"[{self.name}-{lane.index}] episode {record.episode}: version {record.version} "
                f"beta {record.beta:.2f} steps {record.steps} return {record.total_reward:.1f}",
                flush=True,
            )

    def run(self, max_episodes: int | None = None) -> WorkerStats:
        """Collects until the run completes (or about ``max_episodes`` episodes, or
        :meth:`stop`); see :meth:`Worker.run`."""
        n = self.num_envs
        opened = [
            self._retrying(
                "open session",
                functools.partial(self.client.open_session, self.run_id, worker=f"{self.name}-{i}"),
                codes={grpc.StatusCode.UNAVAILABLE},
                attempts=30,
            )
            for i in range(n)
        ]
        run = opened[0].run
        spec = run.spec
        dim = spec.observation_dim
        labels_later = spec.labeling.expert in (pb.EXPERT_KIND_HUMAN, pb.EXPERT_KIND_WEBHOOK)
        if self.vector_expert is None and not (labels_later or spec.algorithm in _FROM_DATASETS):
            raise ValueError(f"run {self.run_id}'s workers label every step: pass an expert(observation, i) -> action")
        if spec.algorithm == pb.ALGORITHM_HG_DAGGER and self.vector_intervene is None:
            raise ValueError("HG-DAgger's expert takes over by its own rule: pass intervene(observation, i) -> bool")
        limit = min(o.max_batch_steps or self.batch_steps for o in opened)
        batch_steps = max(1, min(self.batch_steps, limit))
        acting = _Acting(
            version=opened[0].policy_version,
            beta=opened[0].beta,
            policy=self._fetch(opened[0].policy_version),
            completed=run.status == pb.RUN_STATUS_COMPLETED,
            cancelled=run.status == pb.RUN_STATUS_CANCELLED,
            credit=_Credit.of(opened[0].wants, 0) if opened[0].HasField("wants") else _Credit.full(spec),
            requests=list(opened[0].evaluation_requests),
        )
        lanes = []
        for i, o in enumerate(opened):
            uplink = Uplink(self.client, self.run_id, o.session_id)
            uplink.connect()
            lanes.append(_Lane(i, uplink, Gate(spec, acting.version, acting.beta), acting.version))
        rng = np.random.default_rng(spec.seed ^ (0xA5A5_0000 + self.index))
        stats = self.stats
        evaluations, counted = self._evaluations_per_version(run)
        expert = self.vector_expert
        try:
            while not self._stop.is_set():
                if acting.cancelled:
                    break
                self._evaluate(acting, run, lanes[0].uplink.session_id, evaluations, counted)
                if acting.completed:
                    break
                if max_episodes is not None and stats.episodes >= max_episodes:
                    break
                if not acting.collecting:
                    self._wait_for_next_version(acting, spec)
                    continue
                starting = self._lanes_wanted(acting, n)
                if starting == 0:
                    if self._wait_for_next_version(acting, spec, STALL):
                        continue
                    # The episodes under way elsewhere did not end the iteration: roll out anyway.
                    starting = 1
                version_at_start = acting.version
                if not stats.versions or stats.versions[-1] != acting.version:
                    stats.versions.append(acting.version)
                obs = self._reset(
                    [self._begin(lane, acting, spec) if lane.index < starting else self._idle(lane) for lane in lanes],
                    np.ones(n, dtype=np.bool_),
                )
                while True:
                    choices: list[_Choice | None] = []
                    executed: list[int | np.ndarray] = []
                    for lane in lanes:
                        i = lane.index
                        lane.observation = self._observation(obs[i], dim)
                        if lane.record is None or acting.credit.steps_spent():
                            # Idle (or the steps wanted are out): stepped along, unrecorded,
                            # the expert never asked.
                            choices.append(None)
                            executed.append(acting.policy.act(lane.observation, t=lane.t))
                            continue
                        choice = self._choose(
                            spec,
                            acting,
                            lane.gate,
                            rng,
                            lane.observation,
                            lane.t,
                            expert=None if expert is None else functools.partial(_call_lane, expert, i),
                            would_intervene=functools.partial(self._would_intervene_in, lane.observation, i),
                            simulator_state=None
                            if self.vector_simulator_state is None
                            else functools.partial(self.vector_simulator_state, self.env, i),
                        )
                        if choice.decision.aggregate if labels_later else choice.label is not None:
                            lane.counted += 1
                            acting.credit.spend(1)
                        choices.append(choice)
                        executed.append(choice.executed)
                    next_obs, rewards, terminations, truncations, _ = self.env.step(self._env_actions(executed))
                    reset = np.zeros(n, dtype=np.bool_)
                    for lane, maybe in zip(lanes, choices, strict=True):
                        i, record = lane.index, lane.record
                        if maybe is None or record is None:
                            lane.t += 1
                            continue
                        choice = maybe
                        decision = choice.decision
                        done = bool(
                            terminations[i]
                            or truncations[i]
                            or (self.horizon is not None and lane.t + 1 >= self.horizon)
                            or decision.last
                        )
                        lane.batch.append(
                            choice.message(lane.episode, lane.t, lane.observation, float(rewards[i]), done, acting)
                        )
                        record.steps += 1
                        record.total_reward += float(rewards[i])
                        record.expert_steps += int(decision.expert_executes)
                        record.aggregated_steps += int(decision.aggregate)
                        lane.t += 1
                        if len(lane.batch) >= batch_steps or done:
                            self._send(lane, acting, lanes)
                        if done:
                            # Every episode ends committed, as the single worker's: the acks
                            # say at once when the iteration has its data.
                            self._observe_lanes(lane.uplink.flush(), acting, lanes)
                            self._end_episode(lane, finished=True)
                            reset[i] = True
                    out_of_round = (
                        acting.version != version_at_start
                        or not acting.collecting
                        or acting.credit.steps_spent()
                        or all(lane.record is None and not reset[lane.index] for lane in lanes)
                        or self._stop.is_set()
                        or (max_episodes is not None and stats.episodes >= max_episodes)
                    )
                    if out_of_round:
                        break
                    if reset.any():
                        seeds: list[int | None] = []
                        for lane in lanes:
                            if not reset[lane.index]:
                                seeds.append(None)
                            elif acting.credit.episodes is None or acting.credit.episodes > 0:
                                seeds.append(self._begin(lane, acting, spec))
                            else:
                                # No more episodes wanted: the lane idles until the round ends.
                                seeds.append(self._idle(lane))
                        if all(lane.record is None for lane in lanes):
                            break
                        obs = self._reset(seeds, reset)
                    else:
                        obs = next_obs
                # The round is over: the lanes' episodes in progress are cut (their remaining
                # steps would belong to no iteration's rollouts) and everything sent is waited
                # for, so the server's quota sees whole episodes.
                for lane in lanes:
                    self._send(lane, acting, lanes)
                    self._end_episode(lane, finished=False)
                for lane in lanes:
                    self._observe_lanes(lane.uplink.flush(), acting, lanes)
                if acting.version != version_at_start and not acting.completed:
                    acting.policy = self._fetch(acting.version)
        finally:
            for lane in lanes:
                stats.resent_batches += lane.uplink.resent
                stats.reconnects += lane.uplink.reconnects
                lane.uplink.close()
        stats.completed = acting.completed
        stats.cancelled = acting.cancelled
        return stats


def _call_lane(expert: VectorExpert, i: int, observation: np.ndarray) -> Any:
    return expert(observation, i)
