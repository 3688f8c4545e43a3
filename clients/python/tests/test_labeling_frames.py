"""Runs people label, from Python: a human run whose expert would drive is refused naming
``beta``; a worker with ``frames=True`` sends its environment's render with each step, and the
labeling API serves those frames with the episode before them; action names come from
gymnasium."""

from __future__ import annotations

import json
import struct
import urllib.request
import zlib
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from apprentice_client import Client, InvalidArgument, LocalServer, Worker, action_names, encode_png
from conftest import LABELER_TOKEN


class Corridor(gym.Env[np.ndarray, np.int64]):
    """A walker on a line of 8 cells, drawn as an 8-pixel-wide RGB strip (the walker red):
    the gridworld of these tests, with a render a person can read."""

    cells = 8
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, horizon: int = 6) -> None:
        self.observation_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.render_mode = "rgb_array"
        self.horizon = horizon

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t, self.cell = 0, 0
        return np.array([0.0], dtype=np.float32), {}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        self.cell = min(self.cells - 1, max(0, self.cell + (1 if int(action) == 1 else -1)))
        return np.array([self.cell / (self.cells - 1)], dtype=np.float32), 0.0, False, self.t >= self.horizon, {}

    def render(self) -> np.ndarray:
        image = np.full((2, self.cells, 3), 255, dtype=np.uint8)
        image[:, self.cell] = (255, 0, 0)
        return image


def spec(name: str, **labeling: Any) -> dict[str, Any]:
    return {
        "name": name,
        "observation_dim": 1,
        "action_space": {"discrete": {"n": 2}},
        "algorithm": "dagger",
        "learner": {"kind": "logistic"},
        "quota": {"episodes": 1},
        "iterations": 1,
        "labeling": {"expert": "human", **labeling},
    }


def get(server: LocalServer, path: str) -> tuple[str, bytes]:
    request = urllib.request.Request(server.http_url + path, headers={"authorization": f"Bearer {LABELER_TOKEN}"})
    with urllib.request.urlopen(request, timeout=10) as response:
        return response.headers["content-type"], response.read()


def post(server: LocalServer, path: str, body: dict[str, Any]) -> Any:
    request = urllib.request.Request(
        server.http_url + path,
        data=json.dumps(body).encode(),
        headers={"authorization": f"Bearer {LABELER_TOKEN}", "content-type": "application/json"},
    )
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.load(response)


def png_pixels(data: bytes) -> np.ndarray:
    """The RGB pixels of an 8-bit, unfiltered PNG (what encode_png writes)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    start = data.index(b"IDAT") + 4
    (length,) = struct.unpack(">I", data[start - 8 : start - 4])
    raw = zlib.decompress(data[start : start + length])
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, 1 + width * 3)
    assert (rows[:, 0] == 0).all()
    return rows[:, 1:].reshape(height, width, 3)


def test_a_human_run_whose_expert_would_drive_is_refused_naming_beta(admin: Client) -> None:
    with pytest.raises(InvalidArgument) as refused:
        admin.create_run({**spec("people-default-beta"), "beta": {"kind": "first_then_zero"}})
    assert refused.value.field == "spec.beta"
    assert "local_expert" in refused.value.message
    # With an expert of the workers' own that drives, the same schedule is fine.
    run = admin.create_run({**spec("people-local-expert", local_expert=True), "beta": {"kind": "first_then_zero"}})
    assert run.spec.labeling.local_expert


def test_a_worker_sends_frames_and_the_page_gets_them_with_their_episode(
    admin: Client, worker_client: Client, server: LocalServer
) -> None:
    env = Corridor()
    names = ["left", "right"]
    run = admin.create_run({**spec("people-frames"), "beta": {"kind": "constant", "beta": 0.0}, "action_names": names})
    assert list(run.spec.action_names) == names
    stats = Worker(worker_client, run.id, env, None, frames=True).run(max_episodes=1)
    assert stats.steps == 6

    lease = post(server, f"/v1/runs/{run.id}/queue/lease", {"labeler": "py-person", "max": 6})
    requests = lease["requests"]
    assert [r["t"] for r in requests] == [0, 1, 2, 3, 4, 5]
    last = requests[-1]
    # The context: the newest 4 frames before the request and its own, oldest first.
    assert [f["t"] for f in last["frames"]] == [1, 2, 3, 4, 5]
    content_type, data = get(server, f"/v1/runs/{run.id}/frames/{last['request_id']}")
    assert content_type == "image/png"
    pixels = png_pixels(data)
    assert pixels.shape == (2, 8, 3)
    # Wherever the learner walked, the frame shows the walker: one red cell, the rest white.
    assert int((pixels[0] == (255, 0, 0)).all(axis=1).sum()) == 1
    assert int((pixels[0] == (255, 255, 255)).all(axis=1).sum()) == 7
    _, context = get(server, f"/v1/runs/{run.id}/frames/{last['request_id']}/context?before=2")
    assert [f["t"] for f in json.loads(context)["frames"]] == [3, 4, 5]


def test_frames_are_refused_where_the_workers_label(admin: Client, worker_client: Client) -> None:
    run = admin.create_run({**spec("people-worker-labels"), "labeling": {"expert": "worker"}})
    with pytest.raises(ValueError, match="frames are for human or webhook runs"):
        Worker(worker_client, run.id, Corridor(), lambda obs: 1, frames=True).run(max_episodes=1)


def test_png_and_action_names_helpers() -> None:
    grey = encode_png(np.arange(6, dtype=np.uint8).reshape(2, 3))
    assert grey.startswith(b"\x89PNG") and struct.unpack(">II", grey[16:24]) == (3, 2)
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((2, 2, 3), dtype=np.float32))
    assert action_names(gym.make("CartPole-v1")) == ["push left", "push right"]
    assert action_names(gym.make("MountainCar-v0"))[1] == "don't accelerate"
    assert action_names(Corridor()) == []
