"""The Python worker follows each algorithm's rollout rule (who acts, which steps are
aggregated) the way the server expects it, as the iteration summaries show."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from apprentice_client import Client
from conftest import cartpole_expert, pendulum_expert
from helpers import run_to_completion

CARTPOLE = {"observation_dim": 4, "action_space": {"discrete": {"n": 2}}, "learner": {"kind": "logistic"}}


def spec(algorithm: str, **fields: Any) -> dict[str, Any]:
    return {
        "name": f"algo-{algorithm}",
        "algorithm": algorithm,
        "quota": {"episodes": 2},
        "iterations": 3,
        "seed": 4,
        **CARTPOLE,
        **fields,
    }


def test_behaviour_cloning_lets_the_expert_drive_every_iteration(admin: Client, worker_client: Client) -> None:
    run, stats = run_to_completion(admin, worker_client, spec("bc"), gym.make("CartPole-v1"), cartpole_expert)
    assert [s.beta for s in run.iterations] == [1.0, 1.0, 1.0]
    assert all(r.expert_steps == r.steps == r.aggregated_steps for r in stats.records)
    assert all(s.labeled_steps == s.steps for s in run.iterations)


def test_dagger_with_a_constant_beta_mixes_expert_and_learner(admin: Client, worker_client: Client) -> None:
    run, stats = run_to_completion(
        admin,
        worker_client,
        spec("dagger", beta={"kind": "constant", "beta": 0.5}),
        gym.make("CartPole-v1"),
        cartpole_expert,
    )
    share = sum(r.expert_steps for r in stats.records) / stats.steps
    assert 0.4 < share < 0.6, share
    assert all(s.labeled_steps == s.steps for s in run.iterations)


def test_forward_training_labels_only_its_block_and_ends_the_episode_there(
    admin: Client, worker_client: Client
) -> None:
    k = 30
    run, _stats = run_to_completion(
        admin,
        worker_client,
        spec("forward", options={"forward_steps_per_part": k}),
        gym.make("CartPole-v1"),
        cartpole_expert,
    )
    for summary in run.iterations:
        # Two episodes per iteration, each labeled on its block of k steps only.
        assert summary.labeled_steps == 2 * k, summary
        assert summary.steps == 2 * k * summary.iteration, summary
    policy = worker_client.get_policy(run.id)
    assert policy.structure == "per_timestep" and len(policy.parts) == 3


def test_hg_dagger_aggregates_only_the_experts_takeovers(admin: Client, worker_client: Client) -> None:
    run, _stats = run_to_completion(
        admin,
        worker_client,
        spec("hg_dagger"),
        gym.make("CartPole-v1"),
        cartpole_expert,
        intervene=lambda obs: abs(float(obs[2])) > 0.05,
    )
    first, *later = run.iterations
    assert first.labeled_steps == first.steps  # iteration 1 is expert data
    assert sum(s.takeovers for s in later) > 0
    # Only the steps from a takeover until the state is calm again are labeled (once the
    # learner balances, there may be none at all).
    assert sum(s.labeled_steps for s in later) > 0
    assert all(s.labeled_steps < s.steps for s in later), [(s.labeled_steps, s.steps) for s in later]


def test_query_efficient_asks_where_the_ensemble_disagrees(admin: Client, worker_client: Client) -> None:
    run, _stats = run_to_completion(
        admin,
        worker_client,
        spec(
            "query_efficient", ensemble=3, quota={"episodes": 3}, options={"query_fraction": 0.2, "query_window": 200}
        ),
        gym.make("CartPole-v1"),
        cartpole_expert,
    )
    later = run.iterations[1:]
    asked = sum(s.labeled_steps for s in later) / sum(s.steps for s in later)
    assert 0.0 < asked < 0.5, asked


def test_dart_executes_the_expert_with_the_fitted_noise(admin: Client, worker_client: Client) -> None:
    pendulum = {
        "observation_dim": 3,
        "action_space": {"continuous": {"low": [-2.0], "high": [2.0]}},
        "learner": {"kind": "ridge", "lambda": 0.1},
    }
    run, stats = run_to_completion(
        admin,
        worker_client,
        {**spec("dart"), **pendulum, "quota": {"episodes": 1}},
        gym.make("Pendulum-v1"),
        pendulum_expert,
    )
    assert all(r.expert_steps == r.steps for r in stats.records)
    policy = worker_client.get_policy(run.id, version=2)
    assert policy.expert_noise.shape == (1,) and policy.expert_noise[0] > 0
    rng = np.random.default_rng(0)
    noisy = [float(np.asarray(policy.perturb_expert(np.array([0.5], np.float32), rng))[0]) for _ in range(200)]
    assert np.std(noisy) > 0 and all(-2.0 <= v <= 2.0 for v in noisy)


def test_two_workers_share_a_run_and_every_step_counts_once(admin: Client, worker_client: Client) -> None:
    import threading

    from apprentice_client import Worker

    run = admin.create_run(spec("dagger", quota={"episodes": 3}))
    workers = [Worker(worker_client, run.id, gym.make("CartPole-v1"), cartpole_expert, index=i) for i in range(2)]
    threads = [threading.Thread(target=w.run) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert all(w.stats.completed for w in workers)
    assert all(w.stats.episodes > 0 for w in workers), "both workers collected"
    finished = admin.get_run(run.id)
    assert finished.steps == sum(w.stats.steps for w in workers)
    assert [s.iteration for s in finished.iterations] == [1, 2, 3]


def test_a_worker_for_a_completed_run_returns_at_once(admin: Client, worker_client: Client) -> None:
    from apprentice_client import Worker

    run, _ = run_to_completion(
        admin, worker_client, spec("dagger", iterations=1), gym.make("CartPole-v1"), cartpole_expert
    )
    stats = Worker(worker_client, run.id, gym.make("CartPole-v1"), cartpole_expert).run()
    assert stats.completed and stats.episodes == 0
