"""GUITAR on a user's own simulator: upload expert and offline data, draw reset states, stream
the learner's rollouts through the Python worker, and read the learned reward."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from apprentice_client import Client, Conflict, InvalidArgument, Transition, Worker
from apprentice_client import types as pb
from apprentice_client.client import DATASET_KINDS
from conftest import cartpole_expert

GUITAR_RUN = {
    "name": "cartpole-guitar",
    "observation_dim": 4,
    "action_space": {"discrete": {"n": 2}},
    "algorithm": "guitar",
    "quota": {"episodes": 2},
    "iterations": 1,
    "seed": 5,
    "irl": {"bound": 1.0},
}


def record(policy: Callable[[np.ndarray], int], episodes: int, seed: int, horizon: int) -> list[Transition]:
    """Episodes of CartPole-v1 under ``policy``, with the simulator's state."""
    env = gym.make("CartPole-v1")
    cartpole = env.unwrapped
    assert isinstance(cartpole, CartPoleEnv)
    transitions = []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        for t in range(horizon):
            action = policy(observation)
            assert cartpole.state is not None
            transitions.append(Transition(episode, t, observation.tolist(), action, list(cartpole.state)))
            observation, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    return transitions


#: The expert's and the offline transitions.
Datasets = tuple[list[Transition], list[Transition]]


@pytest.fixture(scope="module")
def data() -> Datasets:
    rng = np.random.default_rng(0)
    expert = record(cartpole_expert, episodes=6, seed=100, horizon=100)
    offline = record(lambda obs: int(rng.integers(2)), episodes=20, seed=200, horizon=100)
    return expert, offline


@pytest.fixture(scope="module")
def run(admin: Client, data: Datasets) -> pb.Run:
    run = admin.create_run(GUITAR_RUN)
    expert, offline = data
    info = admin.upload_dataset(run.id, "demos", "expert", expert, chunk_size=200)
    assert (info.transitions, info.episodes, info.kind) == (len(expert), 6, DATASET_KINDS["expert"])
    admin.upload_dataset(run.id, "wander", "offline", offline)
    return run


def test_datasets_are_listed_and_bad_uploads_name_the_field(admin: Client, run: pb.Run, data: Datasets) -> None:
    expert, _ = data
    assert [(d.name, d.transitions) for d in admin.list_datasets(run.id)] == [
        ("demos", len(expert)),
        ("wander", len(data[1])),
    ]
    with pytest.raises(Conflict):
        admin.upload_dataset(run.id, "demos", "expert", expert)
    broken = list(expert[:10])
    broken[3] = Transition(0, 3, [0.0, 0.0, 0.0], 1)
    with pytest.raises(InvalidArgument) as caught:
        admin.upload_dataset(run.id, "broken", "offline", broken)
    assert caught.value.field == "transitions[3].observation", caught.value.message
    assert [d.name for d in admin.list_datasets(run.id)] == ["demos", "wander"]


def test_sample_resets_draws_from_the_pools(worker_client: Client, run: pb.Run, data: Datasets) -> None:
    expert, offline = data
    expert_states = {tuple(np.asarray(t.observation, dtype=np.float32)) for t in expert}
    drawn = worker_client.sample_resets(run.id, 500, "expert", seed=1)
    assert len(drawn.states) == 500
    assert all(tuple(np.asarray(s.observation, dtype=np.float32)) in expert_states for s in drawn.states)
    assert all(s.source == DATASET_KINDS["expert"] for s in drawn.states)
    # The simulator state travels with each state (here CartPole's own state).
    assert all(np.allclose(s.simulator_state, s.observation) for s in drawn.states)

    quarter = worker_client.sample_resets(run.id, 2000, "mixture", expert_weight=0.25, seed=2)
    share = np.mean([s.source == DATASET_KINDS["expert"] for s in quarter.states])
    assert abs(share - 0.25) < 0.04, share
    pooled = worker_client.sample_resets(run.id, 10, "mixture")
    assert pooled.expert_weight == pytest.approx(len(expert) / (len(expert) + len(offline)))
    starts = worker_client.sample_resets(run.id, 50, "start", seed=3)
    assert all(s.t == 0 for s in starts.states)
    with pytest.raises(InvalidArgument) as caught:
        worker_client.sample_resets(run.id, 0, "expert")
    assert caught.value.field == "n"


def test_the_reward_player_learns_from_the_python_workers_rollouts(
    admin: Client, worker_client: Client, run: pb.Run, data: Datasets
) -> None:
    # Before any rollout: version 0, the zero reward.
    version, rewards = worker_client.reward(run.id, [[0.1, 0.2, 0.3, 0.4]])
    assert version == 0 and rewards.tolist() == [0.0]

    # The learner (the initial policy) drives; nobody labels; the reward player takes a step.
    env = gym.make("CartPole-v1")
    stats = Worker(worker_client, run.id, env, None, simulator_state=lambda e: list(e.unwrapped.state)).run()
    assert stats.completed and all(r.aggregated_steps == 0 and r.expert_steps == 0 for r in stats.records)

    d = worker_client.get_discriminator(run.id)
    assert (d.version, d.iteration) == (1, 1)
    assert len(d.weights) == 4 and np.abs(d.weights).sum() <= d.bound + 1e-9
    assert d.expert_value > d.learner_value
    assert d.loss == pytest.approx(d.expert_value - d.learner_value)

    expert, _ = data
    probe = np.asarray([t.observation for t in expert[:50]], dtype=np.float32)
    version, rewards = worker_client.reward(run.id, probe, actions=[t.action for t in expert[:50]])
    assert version == 1
    assert np.allclose(rewards, probe.astype(np.float64) @ np.asarray(d.weights), atol=1e-9)
    # The expert's states pay more than the learner's own (pole falling to one side).
    learner_states = np.asarray([[0.0, -1.5, 0.2, 2.0]], dtype=np.float32)
    assert rewards.mean() > worker_client.reward(run.id, learner_states)[1][0]

    with pytest.raises(InvalidArgument) as caught:
        worker_client.reward(run.id, probe[:2], actions=[0])
    assert caught.value.field == "actions"
    # The current version first; the stream ends because the run is complete.
    assert [x.version for x in worker_client.watch_discriminator(run.id, timeout=10)] == [1]
