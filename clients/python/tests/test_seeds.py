"""Episode seeds the user chooses: a list (cycled) or a function of the episode number."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from apprentice_client import Client, Worker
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


def _spec(name: str) -> dict[str, Any]:
    return {
        "name": name,
        "observation_dim": 4,
        "action_space": {"discrete": {"n": 2}},
        "algorithm": "bc",
        "quota": {"episodes": 3},
        "iterations": 1,
    }


def test_a_list_of_seeds_is_used_in_order_and_cycled(admin: Client, worker_client: Client) -> None:
    run = admin.create_run(_spec("python-seed-list"))
    env = RecordSeeds(gym.make("CartPole-v1", max_episode_steps=20))
    stats = Worker(worker_client, run.id, env, cartpole_expert, seeds=[7, 8]).run()
    assert stats.completed
    assert env.seeds == [7, 8, 7]
    assert [r.seed for r in stats.records] == [7, 8, 7]


def test_a_seed_function_is_asked_per_episode_and_none_means_unseeded(admin: Client, worker_client: Client) -> None:
    run = admin.create_run(_spec("python-seed-function"))
    env = RecordSeeds(gym.make("CartPole-v1", max_episode_steps=20))
    asked: list[int] = []

    def seed(episode: int) -> int | None:
        asked.append(episode)
        return None if episode == 2 else 100 + episode

    stats = Worker(worker_client, run.id, env, cartpole_expert, seeds=seed).run()
    assert stats.completed
    assert asked == [1, 2, 3]
    assert env.seeds == [101, None, 103]
