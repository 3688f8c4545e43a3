"""DAgger on gymnasium's CartPole-v1 through an apprentice server.

The expert is a hand-written PD controller on the pole's angle and angular velocity (plus a
little cart feedback); it balances the pole for the full 500 steps. The learner is
multinomial logistic regression on the raw observation. Iteration 1 rolls out the expert
alone (beta_1 = 1: behaviour cloning's data); from iteration 2 on the learner drives
(beta_i = 0), the expert labels every state it visits, the server aggregates the labels and
refits, and publishes the next version. At the end every version is evaluated locally, with
numpy, on seeded episodes where the learner drives alone.

Run it against a server::

    APPRENTICE_TOKENS="admin:$ADMIN,worker:$WORKER" target/debug/apprentice serve --data-dir /tmp/cp
    python examples/cartpole_dagger.py --address 127.0.0.1:50051 --token $ADMIN

or let it start one (``--server-binary target/debug/apprentice``). The address and the token
also come from ``APPRENTICE_ADDRESS`` and ``APPRENTICE_TOKEN``; the token needs the admin role
(it creates the run).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from apprentice_client import Client, LocalServer, Worker


def expert(observation: np.ndarray) -> int:
    """Push right when the pole falls right (or is about to), with a little cart feedback."""
    x, x_dot, theta, theta_dot = (float(v) for v in observation)
    return int(0.5 * x + 1.0 * x_dot + 20.0 * theta + 3.0 * theta_dot > 0.0)


def evaluate(policy: Callable[[np.ndarray], int | np.ndarray], episodes: int = 10, seed: int = 1000) -> list[float]:
    """Returns of ``episodes`` seeded CartPole-v1 episodes driven by ``policy(obs) -> action``
    alone (a :class:`LocalPolicy`, or the expert)."""
    env = gym.make("CartPole-v1")
    returns = []
    for k in range(episodes):
        observation, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            observation, reward, terminated, truncated, _ = env.step(int(policy(observation)))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


@dataclass
class IterationResult:
    """One DAgger iteration: what it rolled out and the version its data produced."""

    iteration: int
    beta: float
    labeled_steps: int
    dataset_size: int
    #: The mean return of the worker's rollouts in this iteration (the beta-mixture's).
    rollout_return: float
    #: The version fit on the data aggregated so far, and its mean return driving alone.
    policy_version: int
    learner_return: float


@dataclass
class Result:
    run_id: str
    expert_return: float
    iterations: list[IterationResult] = field(default_factory=list)

    @property
    def final_return(self) -> float:
        return self.iterations[-1].learner_return


def run_dagger(
    admin: Client,
    worker: Client | None = None,
    iterations: int = 6,
    episodes_per_iteration: int = 2,
    evaluation_episodes: int = 10,
    seed: int = 1,
    learner: dict[str, Any] | None = None,
    verbose: bool = False,
) -> Result:
    """Creates the run, runs the Python worker until the run completes, then evaluates every
    published version locally."""
    worker = worker or admin
    run = admin.create_run(
        {
            "name": "cartpole-dagger",
            "observation_dim": 4,
            "action_space": {"discrete": {"n": 2}},
            "algorithm": "dagger",
            "beta": {"kind": "first_then_zero"},
            "learner": learner or {"kind": "logistic", "l2": 0.001},
            "feature_map": {"kind": "identity"},
            "quota": {"episodes": episodes_per_iteration},
            "iterations": iterations,
            "seed": seed,
        }
    )
    env = gym.make("CartPole-v1")
    stats = Worker(worker, run.id, env, expert, verbose=verbose).run()
    env.close()
    rollout_returns = stats.mean_return_by_version()
    finished = admin.get_run(run.id)
    result = Result(run.id, float(np.mean(evaluate(expert, evaluation_episodes))))
    for summary in finished.iterations:
        policy = worker.get_policy(run.id, version=summary.policy_version)
        returns = evaluate(policy, evaluation_episodes)
        result.iterations.append(
            IterationResult(
                iteration=summary.iteration,
                beta=round(float(summary.beta), 6),
                labeled_steps=int(summary.labeled_steps),
                dataset_size=int(summary.dataset_size),
                rollout_return=rollout_returns.get(summary.iteration, float("nan")),
                policy_version=int(summary.policy_version),
                learner_return=float(np.mean(returns)),
            )
        )
    return result


def print_table(result: Result) -> None:
    print(f"run {result.run_id}: expert mean return {result.expert_return:.1f}")
    print("iteration  beta  labels  |D|    rollout return  version  learner return (local, numpy)")
    for r in result.iterations:
        print(
            f"{r.iteration:9d}  {r.beta:4.2f}  {r.labeled_steps:6d}  {r.dataset_size:5d}  "
            f"{r.rollout_return:14.1f}  {r.policy_version:7d}  {r.learner_return:8.1f}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--address", default=os.environ.get("APPRENTICE_ADDRESS", "127.0.0.1:50051"))
    parser.add_argument("--token", default=os.environ.get("APPRENTICE_TOKEN"), help="an admin token")
    parser.add_argument("--server-binary", help="start a server from this apprentice binary instead")
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per iteration (the quota)")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--verbose", action="store_true", help="a line per rollout episode")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = parser.parse_args(argv)

    server = None
    if args.server_binary:
        token = secrets.token_hex(16)
        server = LocalServer(args.server_binary, tokens={"admin": token}).start()
        address = server.grpc_address
    else:
        address, token = args.address, args.token
    try:
        with Client(address, token=token) as client:
            result = run_dagger(
                client,
                iterations=args.iterations,
                episodes_per_iteration=args.episodes,
                evaluation_episodes=args.eval_episodes,
                seed=args.seed,
                verbose=args.verbose,
            )
    finally:
        if server is not None:
            server.stop()
    if args.json:
        print(
            json.dumps(
                {
                    "run_id": result.run_id,
                    "expert_return": result.expert_return,
                    "iterations": [asdict(r) for r in result.iterations],
                }
            )
        )
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
