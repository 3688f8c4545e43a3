"""The vector-env worker: several CartPoles stepping together in one process, one session per
sub-environment, under every autoreset mode; its seeds, its privileged expert, and its
evaluation episodes, which score a version exactly as one environment would."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from apprentice_client import Client, LocalPolicy, VectorWorker
from conftest import cartpole_expert


class RecordSeeds(gym.Wrapper[np.ndarray, int, np.ndarray, int]):
    """Remembers the seed of every reset."""

    def __init__(self, env: gym.Env[np.ndarray, int]) -> None:
        super().__init__(env)
        self.seeds: list[int | None] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        self.seeds.append(seed)
        return self.env.reset(seed=seed, options=options)


def _spec(name: str, **extra: Any) -> dict[str, Any]:
    return {
        "name": name,
        "observation_dim": 4,
        "action_space": {"discrete": {"n": 2}},
        "algorithm": "dagger",
        "quota": {"steps": 600},
        "iterations": 4,
        "seed": 2,
        **extra,
    }


def _local_return(policy: LocalPolicy, seed: int, horizon: int) -> float:
    """One episode of the policy alone in a single CartPole, with the worker's draws."""
    env = gym.make("CartPole-v1", max_episode_steps=horizon)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    total = 0.0
    for t in range(horizon):
        action = policy.act(np.asarray(obs, dtype=np.float32), t=t, draw=float(rng.random()))
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        if terminated or truncated:
            break
    return total


@pytest.mark.parametrize(
    ("mode", "autoreset"),
    [("sync", "NextStep"), ("sync", "SameStep"), ("sync", "Disabled"), ("async", "NextStep")],
)
def test_dagger_over_a_vector_env_learns_under_every_autoreset_mode(
    admin: Client, worker_client: Client, mode: str, autoreset: str
) -> None:
    run = admin.create_run(_spec(f"python-vector-{mode}-{autoreset}"))
    vector_kwargs: dict[str, Any] = {"autoreset_mode": gym.vector.AutoresetMode(autoreset)}
    if mode == "async":
        # Sub-processes started by spawn, not fork: this process has live gRPC channels, and
        # a fork copies their threads' locks in whatever state they are.
        vector_kwargs["context"] = "spawn"
    venv = gym.make_vec(
        "CartPole-v1",
        num_envs=3,
        vectorization_mode=mode,
        vector_kwargs=vector_kwargs,
        max_episode_steps=200,
    )
    try:
        stats = VectorWorker(worker_client, run.id, venv, lambda obs, i: cartpole_expert(obs)).run()
    finally:
        venv.close()
    assert stats.completed
    finished = admin.get_run(run.id)
    # Every step the lanes sent was stored under the run's rules (a session's episodes in
    # order, t counting up), and every lane collected.
    assert finished.steps == stats.steps
    assert {r.env_index for r in stats.records} == {0, 1, 2}
    assert [s.iteration for s in finished.iterations] == [1, 2, 3, 4]
    assert all(r.steps <= 200 for r in stats.records)
    final = admin.get_policy(run.id)
    returns = [_local_return(final, seed, 200) for seed in range(5)]
    assert np.mean(returns) >= 150, returns


def test_the_lanes_take_the_users_seeds_and_a_privileged_expert_reads_its_sub_env(
    admin: Client, worker_client: Client
) -> None:
    run = admin.create_run(_spec("python-vector-seeds", iterations=1, quota={"episodes": 5}))
    venv = gym.vector.SyncVectorEnv(
        [lambda: RecordSeeds(gym.make("CartPole-v1", max_episode_steps=30)) for _ in range(2)]
    )
    mismatches: list[int] = []

    def expert(observation: np.ndarray, i: int) -> int:
        # The simulator's own state: called before step, it is the state the observation shows.
        state = np.asarray(venv.envs[i].unwrapped.state, dtype=np.float32)  # type: ignore[attr-defined]
        if not np.allclose(state, observation):
            mismatches.append(i)
        return cartpole_expert(state)

    stats = VectorWorker(worker_client, run.id, venv, expert, seeds=[50, 51, 52]).run()
    venv.close()
    assert stats.completed
    assert mismatches == []
    # The expert balances both poles for the 30 steps, so the lanes end their episodes
    # together; the k-th episode started takes seeds[(k - 1) % 3], lane 0 first. After the
    # second pair the iteration wants one more of its 5 episodes: lane 0 rolls it out, and
    # lane 1, reset unseeded, idles rather than start a sixth the commit would set aside.
    assert [(r.env_index, r.seed) for r in stats.records] == [(0, 50), (1, 51), (0, 52), (1, 50), (0, 51)]
    recorded = [venv.envs[i].seeds for i in range(2)]  # type: ignore[attr-defined]
    assert recorded[0] == [50, 52, 51]
    # (An idle lane's sub-environment steps along with the others, autoreset unseeded.)
    assert recorded[1][:2] == [51, 50] and set(recorded[1][2:]) == {None}
    assert admin.get_run(run.id).iterations[0].surplus_steps == 0


def test_vector_evaluation_episodes_score_a_version_as_one_environment_would(
    admin: Client, worker_client: Client
) -> None:
    run = admin.create_run(_spec("python-vector-evaluation", iterations=2, evaluation_episodes=4))
    venv = gym.make_vec("CartPole-v1", num_envs=3, vectorization_mode="sync", max_episode_steps=200)
    stats = VectorWorker(worker_client, run.id, venv, lambda obs, i: cartpole_expert(obs)).run()
    venv.close()
    assert stats.completed
    assert sorted(stats.reports) == [2, 3]
    # Four episodes on three lanes: one lane took a second seed.
    assert sorted({r.env_index for r in stats.evaluations}) == [0, 1, 2]
    finished = admin.get_run(run.id)
    seeds = [r.seed for r in stats.evaluations if r.version == 2]
    for summary in finished.iterations:
        version = summary.policy_version
        assert summary.evaluation.episodes == 4
        policy = admin.get_policy(run.id, version=version)
        local = [_local_return(policy, seed, 200) for seed in seeds]
        assert summary.evaluation.mean_return == pytest.approx(np.mean(local)), (version, local)
