"""Shared helpers of the tests: run a spec to completion through the Python worker, fetch a
policy's HTTP JSON, and a small image environment for the CNN learner."""

from __future__ import annotations

import json
import urllib.request
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from apprentice_client import Client, LocalServer, Worker, WorkerStats
from apprentice_client import types as pb


def run_to_completion(
    admin: Client,
    worker_client: Client,
    spec: dict[str, Any],
    env: Any,
    expert: Callable[[np.ndarray], Any] | None,
    **worker_options: Any,
) -> tuple[pb.Run, WorkerStats]:
    """Creates the run, drives it with one Python worker until it completes, returns the
    finished run and the worker's stats."""
    run = admin.create_run(spec)
    stats = Worker(worker_client, run.id, env, expert, **worker_options).run()
    assert stats.completed, f"the worker stopped before run {run.id} completed"
    return admin.get_run(run.id), stats


def http_policy(server: LocalServer, token: str, run_id: str, version: int = 0) -> dict[str, Any]:
    """``GET /v1/runs/{id}/policy`` as JSON."""
    url = f"{server.http_url}/v1/runs/{run_id}/policy" + (f"?version={version}" if version else "")
    request = urllib.request.Request(url, headers={"authorization": f"Bearer {token}"})
    with urllib.request.urlopen(request, timeout=10) as response:
        policy: dict[str, Any] = json.load(response)
        return policy


class BrightSide(gym.Env[np.ndarray, np.int64]):
    """An 11 x 11 grayscale image plus one extra value; action 1 when the right half is the
    brighter one. For the CNN learner."""

    side = 11
    metadata: dict[str, Any] = {}  # noqa: RUF012 (gym.Env declares it an instance attribute)

    def __init__(self, horizon: int = 40) -> None:
        self.observation_space: gym.spaces.Box = gym.spaces.Box(0.0, 1.0, (self.side * self.side + 1,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.horizon = horizon

    def _observe(self) -> np.ndarray:
        image = self.np_random.random((self.side, self.side)).astype(np.float32)
        image[:, : self.side // 2] *= self.np_random.uniform(0.5, 1.5)
        return np.concatenate([image.ravel(), [self.np_random.random()]]).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        self.obs = self._observe()
        return self.obs, {}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        self.obs = self._observe()
        return self.obs, 0.0, False, self.t >= self.horizon, {}


def bright_side_expert(observation: np.ndarray) -> int:
    side = BrightSide.side
    image = np.asarray(observation[: side * side]).reshape(side, side)
    return int(image[:, side // 2 + 1 :].mean() > image[:, : side // 2].mean())


class TwoKnobs(gym.Env[np.ndarray, np.ndarray]):
    """A point drawn in [-1, 1]^2 each step and a ``MultiDiscrete([3, 2])`` action: knob 0 by
    which third the first value lies in, knob 1 by the sign of the second; reward 1 per knob
    set as the expert sets it. For multi-discrete action spaces."""

    nvec = (3, 2)
    metadata: dict[str, Any] = {}  # noqa: RUF012 (gym.Env declares it an instance attribute)

    def __init__(self, horizon: int = 50) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.MultiDiscrete(list(self.nvec))
        self.horizon = horizon

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        self.obs = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        return self.obs, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        reward = float(np.sum(np.asarray(action) == two_knobs_expert(self.obs)))
        self.obs = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        return self.obs, reward, False, self.t >= self.horizon, {}


def two_knobs_expert(observation: np.ndarray) -> np.ndarray:
    x, y = (float(v) for v in observation)
    first = 0 if x < -1 / 3 else (1 if x < 1 / 3 else 2)
    return np.array([first, int(y > 0.0)], dtype=np.int64)


class RedOrBlue(gym.Env[np.ndarray, np.int64]):
    """An 8 x 8 RGB image as gymnasium renders pixels (a uint8 ``Box`` of shape (H, W, 3),
    channels last): a dim noisy background and one bright 3 x 3 square, red or blue. Stack two
    with ``FrameStackObservation``; :func:`newest_is_red_expert` acts 1 when the newest
    frame's square is red, so the older frame is a distractor. For the CNN on pixels."""

    side = 8
    metadata: dict[str, Any] = {}  # noqa: RUF012 (gym.Env declares it an instance attribute)

    def __init__(self, horizon: int = 40) -> None:
        self.observation_space: gym.spaces.Box = gym.spaces.Box(0, 255, (self.side, self.side, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(2)
        self.horizon = horizon

    def _observe(self) -> np.ndarray:
        image = self.np_random.integers(0, 40, (self.side, self.side, 3), dtype=np.uint8)
        top, left = self.np_random.integers(0, self.side - 2, 2)
        channel = 0 if self.np_random.random() < 0.5 else 2
        image[top : top + 3, left : left + 3, channel] = 255
        return image

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        return self._observe(), {}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        return self._observe(), 0.0, False, self.t >= self.horizon, {}


def red_or_blue_stack(frames: int = 2) -> gym.Env[Any, Any]:
    """:class:`RedOrBlue` with gymnasium's own frame stack: (frames, H, W, 3) uint8, oldest first."""
    return gym.wrappers.FrameStackObservation(RedOrBlue(), frames)


def newest_is_red_expert(observation: np.ndarray) -> int:
    """1 when the newest frame's square is red (the flattened stack, as the worker passes it)."""
    side = RedOrBlue.side
    newest = np.asarray(observation).reshape(-1, side, side, 3)[-1].astype(np.int64)
    return int(newest[:, :, 0].max() > newest[:, :, 2].max())


PIXEL_CNN = {
    "kind": "cnn",
    "epochs": 30,
    "batch_size": 32,
    "learning_rate": 3e-3,
    "image_height": RedOrBlue.side,
    "image_width": RedOrBlue.side,
    "image_channels": 3,
    "frame_stack": 2,
    "conv": [{"filters": 6, "kernel": 3, "stride": 1}, {"filters": 8, "kernel": 3, "stride": 2}],
    "dense": [16, 8],
}


class Reach(gym.Env[np.ndarray, np.ndarray]):
    """The server's built-in ``reach`` as a gymnasium environment: a point in [-1, 1]^2 starts
    near (-0.6, -0.6), each action in [-1, 1]^2 moves it by 0.1 * action, each step pays minus
    the distance to the goal (0.8, 0.8); 40 steps."""

    goal = np.array([0.8, 0.8])
    metadata: dict[str, Any] = {}  # noqa: RUF012 (gym.Env declares it an instance attribute)

    def __init__(self, horizon: int = 40) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.horizon = horizon

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        self.position = np.array([-0.6, -0.6]) + self.np_random.uniform(-0.2, 0.2, 2)
        return self.position.astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        velocity = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.position = np.clip(self.position + 0.1 * velocity, -1.0, 1.0)
        reward = -float(np.linalg.norm(self.position - self.goal))
        return self.position.astype(np.float32), reward, False, self.t >= self.horizon, {}


def reach_expert(observation: np.ndarray) -> np.ndarray:
    """The built-in expert: a proportional controller to the goal."""
    return np.clip(5.0 * (Reach.goal - np.asarray(observation, dtype=np.float64)), -1.0, 1.0).astype(np.float32)
