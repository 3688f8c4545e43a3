"""A ``live=True`` worker under takeover: a gymnasium CartPole streams live at 30 steps a second,
a person (this test, over the console's HTTP routes) takes it over, pushes right, then left,
and lets go; the stored steps show exactly the person's segment labeled with their actions,
and they count as the iteration's labels."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from typing import Any

import gymnasium as gym
import pytest

from apprentice_client import Client, LocalServer, Worker
from conftest import LABELER_TOKEN


def _request(server: LocalServer, method: str, path: str, body: Any = None) -> tuple[int, Any]:
    request = urllib.request.Request(
        f"{server.http_url}{path}",
        method=method,
        data=None if body is None else json.dumps(body).encode(),
        headers={"authorization": f"Bearer {LABELER_TOKEN}", "content-type": "application/json"},
    )
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status, json.load(response)
    except urllib.error.HTTPError as error:
        return error.code, json.load(error)


def _wait(what: str, check: Any, timeout: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"{what} never happened")


def test_a_live_worker_is_driven_by_the_person_who_holds_it(
    server: LocalServer, admin: Client, worker_client: Client
) -> None:
    run = admin.create_run(
        {
            "name": "python-live",
            "observation_dim": 4,
            "action_space": {"discrete": {"n": 2}},
            "algorithm": "hg_dagger",
            "quota": {"steps": 100000},
            "iterations": 1,
            "action_names": ["push left", "push right"],
            "live": {"frames_per_second": 30},
        }
    )
    assert run.spec.live.frames_per_second == 30
    worker = Worker(worker_client, run.id, gym.make("CartPole-v1"), None, live=True)
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    try:
        workers = _wait(
            "the worker going live",
            lambda: _request(server, "GET", f"/v1/runs/{run.id}/live/workers")[1]["workers"],
        )
        session = workers[0]["worker"]
        # The console: its first line names it; it holds what it takes while open.
        console_stream = urllib.request.urlopen(
            urllib.request.Request(
                f"{server.http_url}/v1/runs/{run.id}/live/console?labeler=carol",
                headers={"authorization": f"Bearer {LABELER_TOKEN}"},
            ),
            timeout=10,
        )
        hello = json.loads(console_stream.readline())
        console = hello["console"]
        status, taken = _request(
            server, "POST", f"/v1/runs/{run.id}/live/takeover", {"console": console, "worker": session}
        )
        assert status == 200, taken
        for action in (1, 0):
            status, _ = _request(
                server,
                "POST",
                f"/v1/runs/{run.id}/live/act",
                {"console": console, "worker": session, "action": {"discrete": action}},
            )
            assert status == 200
            time.sleep(0.4)
        status, _ = _request(server, "POST", f"/v1/runs/{run.id}/live/release", {"console": console, "worker": session})
        assert status == 200
        console_stream.close()
        time.sleep(1.5)  # the driven steps commit a second at a time
        segments = _wait(
            "the segment's steps",
            lambda: [
                s
                for s in _request(server, "GET", f"/v1/runs/{run.id}/live/takeovers")[1]
                if s["end_reason"] == "released" and s["steps"] > 0
            ],
        )
        segment = segments[0]
        assert segment["labeler"] == "carol" and segment["segment"] == taken["segment"]
        # Some two dozen steps at 30 a second; they are the iteration's labels.
        assert 12 <= segment["steps"] <= 40, segment
        assert admin.get_run(run.id).labeled_steps == segment["steps"]
    finally:
        worker.stop()
        thread.join(timeout=10)
    # The worker executed the person's actions for exactly the segment's steps, and the
    # learner's own before and after.
    driven = sum(record.expert_steps for record in worker.stats.records)
    assert driven == segment["steps"], (driven, segment)
    assert worker.stats.steps > driven
