"""Linear learners on LunarLander-v3's raw observations, with and without input standardisation.

Behaviour cloning (or DAgger) of gymnasium's own heuristic lander, through an apprentice
server, with multinomial logistic regression on random Fourier or polynomial features, and the
MLP for reference. Each learner is fit on the same kind of data; its last version is evaluated
locally, with numpy, on seeded episodes where it flies alone. ``standardize`` replaces every
observation value by (x - mean) / sd, the mean and sd fitted on D at the first fit and carried
in the policy.

It needs Box2D: ``pip install "gymnasium[box2d]"`` (the wheels of ``box2d`` and ``pygame``).
Run it with a server binary::

    python examples/lunar_lander_standardize.py --server-binary target/release/apprentice

or against a running server (``--address``, ``--token`` with the admin role).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.lunar_lander import heuristic

from apprentice_client import Client, LocalPolicy, LocalServer, Worker

RFF = {"kind": "random_fourier", "features": 256, "bandwidth": 1.0, "seed": 1}

#: name -> (learner, feature map)
LEARNERS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "rff-raw": ({"kind": "logistic", "standardize": False}, RFF),
    "rff-standardized": ({"kind": "logistic", "standardize": True}, RFF),
    "polynomial-raw": ({"kind": "logistic", "standardize": False}, {"kind": "polynomial"}),
    "polynomial-standardized": ({"kind": "logistic", "standardize": True}, {"kind": "polynomial"}),
    "identity": ({"kind": "logistic"}, {"kind": "identity"}),
    "mlp": ({"kind": "mlp", "epochs": 20}, {"kind": "identity"}),
}


def make_env() -> gym.Env[Any, Any]:
    return gym.make("LunarLander-v3")


def expert(observation: np.ndarray, env: gym.Env[Any, Any]) -> int:
    return int(heuristic(env.unwrapped, np.asarray(observation, dtype=np.float64)))  # type: ignore[no-untyped-call]


def evaluate(policy: LocalPolicy | None, episodes: int, seed: int = 10_000) -> list[float]:
    """Returns of seeded episodes flown by ``policy`` alone (the heuristic when ``None``)."""
    env = make_env()
    returns = []
    for k in range(episodes):
        observation, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action = expert(observation, env) if policy is None else int(policy.act(observation))
            observation, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


def run_one(
    client: Client, name: str, algorithm: str, episodes: int, iterations: int, evaluation: int, seed: int
) -> dict[str, Any]:
    learner, feature_map = LEARNERS[name]
    run = client.create_run(
        {
            "name": f"lunar-{algorithm}-{name}",
            "observation_dim": 8,
            "action_space": {"discrete": {"n": 4}},
            "algorithm": algorithm,
            "learner": learner,
            "feature_map": feature_map,
            "quota": {"episodes": episodes},
            "iterations": iterations,
            "seed": seed,
        }
    )
    env = make_env()
    started = time.monotonic()
    Worker(client, run.id, env, lambda obs: expert(obs, env), index=seed).run()
    seconds = time.monotonic() - started
    env.close()
    finished = client.get_run(run.id)
    policy = client.get_policy(run.id)
    returns = evaluate(policy, evaluation)
    return {
        "learner": name,
        "algorithm": algorithm,
        "dataset_size": int(finished.iterations[-1].dataset_size),
        "mean_return": float(np.mean(returns)),
        "sd_return": float(np.std(returns)),
        "seconds": round(seconds, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--address", default=os.environ.get("APPRENTICE_ADDRESS", "127.0.0.1:50051"))
    parser.add_argument("--token", default=os.environ.get("APPRENTICE_TOKEN"), help="an admin token")
    parser.add_argument("--server-binary", help="start a server from this apprentice binary instead")
    parser.add_argument("--algorithm", default="bc", choices=["bc", "dagger"])
    parser.add_argument("--episodes", type=int, default=10, help="episodes per iteration (the quota)")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--learners", nargs="*", default=list(LEARNERS), choices=list(LEARNERS))
    args = parser.parse_args(argv)

    server = None
    if args.server_binary:
        token = secrets.token_hex(16)
        server = LocalServer(args.server_binary, tokens={"admin": token}).start()
        address = server.grpc_address
    else:
        address, token = args.address, args.token
    results = []
    try:
        with Client(address, token=token) as client:
            expert_returns = evaluate(None, args.eval_episodes)
            print(f"heuristic expert: mean return {np.mean(expert_returns):.1f} over {args.eval_episodes} episodes")
            for name in args.learners:
                result = run_one(
                    client, name, args.algorithm, args.episodes, args.iterations, args.eval_episodes, args.seed
                )
                results.append(result)
                print(json.dumps(result), flush=True)
    finally:
        if server is not None:
            server.stop()
    print()
    print("| learner | algorithm | |D| | mean return (sd) |")
    print("| --- | --- | --- | --- |")
    for r in results:
        returns = f"{r['mean_return']:.1f} ({r['sd_return']:.1f})"
        print(f"| {r['learner']} | {r['algorithm']} | {r['dataset_size']} | {returns} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
