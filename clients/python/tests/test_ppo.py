"""A GUITAR run on the server's continuous ``reach``: PPO publishes a Beta policy, which the
Python client evaluates locally as the server's ``Act`` does."""

from __future__ import annotations

import numpy as np

from apprentice_client import BetaPart, Client, LocalPolicy, LocalServer, Transition, Worker
from conftest import ADMIN_TOKEN
from helpers import Reach, http_policy, reach_expert

REACH_GUITAR = {
    "name": "reach-guitar-ppo",
    "observation_dim": 2,
    "action_space": {"continuous": {"low": [-1.0, -1.0], "high": [1.0, 1.0]}},
    "algorithm": "guitar",
    "environment": {"name": "reach", "seed": 1},
    "quota": {"episodes": 2},
    "iterations": 1,
    "evaluation_episodes": 2,
    "seed": 2,
    "irl": {"ppo": {"updates": 2, "steps_per_update": 256, "epochs": 2}},
}


def record(episodes: int, noise: float, seed: int) -> list[Transition]:
    env, rng = Reach(), np.random.default_rng(seed)
    transitions = []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed * 100 + episode)
        for t in range(env.horizon):
            action = np.clip(reach_expert(observation) + noise * 2.0 * rng.standard_normal(2), -1, 1)
            action = action.astype(np.float32).tolist()
            transitions.append(Transition(episode, t, observation.tolist(), action, observation.tolist()))
            observation, _, _, truncated, _ = env.step(action)
            if truncated:
                break
    return transitions


def test_ppo_publishes_a_beta_policy_that_acts_locally_as_on_the_server(
    server: LocalServer, admin: Client, worker_client: Client
) -> None:
    run = admin.create_run(REACH_GUITAR)
    assert admin.get_run(run.id).spec.irl.ppo.steps_per_update == 256
    admin.upload_dataset(run.id, "expert", "expert", record(5, 0.0, 1))
    admin.upload_dataset(run.id, "offline", "offline", record(5, 0.3, 2))
    stats = Worker(worker_client, run.id, Reach(), None, simulator_state=lambda e: e.position.tolist()).run()
    assert stats.completed

    policy = worker_client.get_policy(run.id)
    assert policy.version == 2 and isinstance(policy.parts[0], BetaPart)
    states = np.random.default_rng(5).uniform(-1.0, 1.0, (200, 2)).astype(np.float32)
    local = policy.act_batch(states)
    remote = worker_client.act(run.id, states)
    assert np.array_equal(local, remote), f"{local[local != remote][:5]} vs {remote[local != remote][:5]}"
    assert np.all((local >= -1.0) & (local <= 1.0))
    from_json = LocalPolicy.from_json(http_policy(server, ADMIN_TOKEN, run.id))
    assert np.array_equal(from_json.act_batch(states), local)
