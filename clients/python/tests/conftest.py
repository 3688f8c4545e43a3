"""Fixtures: a real apprentice server process, clients with each role's token, and the
CartPole expert.

The server binary is ``$APPRENTICE_BIN``, or the repository's ``target/debug/apprentice``
(what ``cargo test`` builds). Each test session starts one server with a temporary data folder,
tokens on and free loopback ports, and stops it at the end; tests that restart a server start
their own.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from apprentice_client import Client, LocalServer

REPO = Path(__file__).resolve().parents[3]
ADMIN_TOKEN = "admin-token-for-the-python-tests"
WORKER_TOKEN = "worker-token-for-the-python-tests"
LABELER_TOKEN = "labeler-token-for-the-python-tests"
TOKENS = {"admin": ADMIN_TOKEN, "worker": WORKER_TOKEN, "labeler": LABELER_TOKEN}


def apprentice_binary() -> Path:
    """``$APPRENTICE_BIN`` or ``target/debug/apprentice`` of the repository."""
    return Path(os.environ.get("APPRENTICE_BIN") or REPO / "target" / "debug" / "apprentice")


@pytest.fixture(scope="session")
def binary() -> Path:
    path = apprentice_binary()
    if not path.is_file():
        pytest.fail(
            f"no apprentice binary at {path}: run `cargo build` in the repository or set APPRENTICE_BIN",
            pytrace=False,
        )
    return path


@pytest.fixture(scope="session")
def server(binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalServer]:
    """One server for the whole session (tests create their own runs)."""
    srv = LocalServer(binary, tokens=TOKENS, data_dir=tmp_path_factory.mktemp("server"))
    srv.start()
    yield srv
    code = srv.stop()
    assert code == 0, f"the server exited with {code}:\n{srv.log_tail()}"


@pytest.fixture(scope="session")
def admin(server: LocalServer) -> Iterator[Client]:
    with Client(server.grpc_address, token=ADMIN_TOKEN) as client:
        yield client


@pytest.fixture(scope="session")
def worker_client(server: LocalServer) -> Iterator[Client]:
    with Client(server.grpc_address, token=WORKER_TOKEN) as client:
        yield client


def cartpole_expert(observation: np.ndarray) -> int:
    """A hand-written PD controller on the pole's angle and angular velocity, with a little
    cart feedback so it stays on the track: balances CartPole-v1 for the full 500 steps."""
    x, x_dot, theta, theta_dot = (float(v) for v in observation)
    return int(0.5 * x + 1.0 * x_dot + 20.0 * theta + 3.0 * theta_dot > 0.0)


def pendulum_expert(observation: np.ndarray) -> np.ndarray:
    """A crude energy-pumping and balancing controller for Pendulum-v1 (any deterministic
    continuous expert does for the inference tests)."""
    cos_th, sin_th, th_dot = (float(v) for v in observation)
    if cos_th > 0.8:
        torque = -10.0 * np.arctan2(sin_th, cos_th) - 2.0 * th_dot
    else:
        torque = 2.0 * np.sign(th_dot * cos_th + 1e-6)
    return np.array([np.clip(torque, -2.0, 2.0)], dtype=np.float32)
