"""People label a gymnasium environment through the labeling page, seeing its frames.

Creates a ``human`` DAgger run for a gymnasium environment (CartPole-v1 by default; any
environment with ``render_mode="rgb_array"`` and a discrete or Box action space does), named
actions from gymnasium (``action_names``), and a schedule where the learner acts (beta = 0:
a person answering through the queue cannot drive). A Python worker rolls the learner out and
streams every step with the environment's render as a PNG frame; open the printed URL, give
your name, and label with the number keys while the frame strip shows the episode so far.

    APPRENTICE_TOKENS="admin:$ADMIN,worker:$ADMIN,labeler:$LABELER" \\
        target/debug/apprentice serve --data-dir /tmp/people
    pip install "gymnasium[classic-control]"    # pygame, for CartPole's render
    python examples/human_labels_with_frames.py --address 127.0.0.1:50051 --token $ADMIN \\
        --http http://127.0.0.1:8080 --labeler-token $LABELER
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import gymnasium as gym

from apprentice_client import Client, Worker, action_names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--address", default=os.environ.get("APPRENTICE_ADDRESS", "127.0.0.1:50051"))
    parser.add_argument("--token", default=os.environ.get("APPRENTICE_TOKEN"))
    parser.add_argument("--http", default="http://127.0.0.1:8080", help="the server's HTTP address, for the page's URL")
    parser.add_argument("--labeler-token", default="LABELER_TOKEN", help="put in the page's URL")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per iteration")
    args = parser.parse_args()

    env = gym.make(args.env, render_mode="rgb_array")
    space = env.action_space
    action_space: dict[str, Any]
    learner: dict[str, Any]
    if isinstance(space, gym.spaces.Discrete):
        action_space = {"discrete": {"n": int(space.n)}}
        learner = {"kind": "logistic"}
    elif isinstance(space, gym.spaces.Box):
        action_space = {"continuous": {"low": space.low.tolist(), "high": space.high.tolist()}}
        learner = {"kind": "ridge", "lambda": 1.0}
    else:
        raise SystemExit(f"{args.env}: a Discrete or Box action space is needed, not {space}")
    observation_dim = int(gym.spaces.flatdim(env.observation_space))
    with Client(args.address, token=args.token) as client:
        run = client.create_run(
            {
                "name": f"people-{args.env}",
                "observation_dim": observation_dim,
                "action_space": action_space,
                "action_names": action_names(env),
                "algorithm": "dagger",
                # The learner acts in every iteration; the people label what it visits.
                "beta": {"kind": "constant", "beta": 0.0},
                "learner": learner,
                "quota": {"episodes": args.episodes},
                "iterations": args.iterations,
                "labeling": {"expert": "human", "keep_frames": 2000},
            }
        )
        print(f"label at {args.http}/label#run={run.id}&token={args.labeler_token}", flush=True)
        # No expert: the labels come from the page. frames=True sends env.render() with each step.
        stats = Worker(client, run.id, env, None, frames=True, verbose=True).run()
        print(f"run {run.id}: {stats.episodes} episodes, {stats.steps} steps streamed with frames")


if __name__ == "__main__":
    main()
