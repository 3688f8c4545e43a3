"""What a user sees when something is wrong: clear exceptions with the status code, the
server's message and the field it names."""

from __future__ import annotations

import grpc
import gymnasium as gym
import numpy as np
import pytest

from apprentice_client import (
    Client,
    Conflict,
    InvalidArgument,
    LocalServer,
    NotFound,
    PermissionDenied,
    Unauthenticated,
    Worker,
)
from apprentice_client import types as pb

CARTPOLE_RUN = {
    "name": "errors",
    "observation_dim": 4,
    "action_space": {"discrete": {"n": 2}},
    "algorithm": "dagger",
    "quota": {"episodes": 1},
    "iterations": 1,
}


@pytest.fixture(scope="module")
def run(admin: Client) -> pb.Run:
    return admin.create_run(CARTPOLE_RUN)


def test_a_wrong_token_is_unauthenticated(server: LocalServer, run: pb.Run) -> None:
    with (
        Client(server.grpc_address, token="not-a-token-of-this-server") as stranger,
        pytest.raises(Unauthenticated) as caught,
    ):
        stranger.get_run(run.id)
    error = caught.value
    assert error.code == grpc.StatusCode.UNAUTHENTICATED
    assert "bearer token" in error.message
    assert "Runs.GetRun" in str(error) and "UNAUTHENTICATED" in str(error)


def test_no_token_is_unauthenticated(server: LocalServer, run: pb.Run) -> None:
    with Client(server.grpc_address) as anonymous, pytest.raises(Unauthenticated):
        anonymous.act(run.id, [0.0, 0.0, 0.0, 0.0])


def test_if_absent_finds_the_run_of_its_name_or_says_the_spec_differs(admin: Client) -> None:
    spec = {**CARTPOLE_RUN, "name": "errors-if-absent"}
    first = admin.create_run(spec, if_absent=True)
    assert admin.create_run(spec, if_absent=True).id == first.id
    with pytest.raises(Conflict) as caught:
        admin.create_run({**spec, "iterations": 2}, if_absent=True)
    assert caught.value.code == grpc.StatusCode.ALREADY_EXISTS
    assert first.id in caught.value.message


def test_a_worker_may_not_create_runs(worker_client: Client) -> None:
    with pytest.raises(PermissionDenied) as caught:
        worker_client.create_run(CARTPOLE_RUN)
    assert caught.value.code == grpc.StatusCode.PERMISSION_DENIED


def test_an_observation_of_the_wrong_length_names_the_field(worker_client: Client, run: pb.Run) -> None:
    with pytest.raises(InvalidArgument) as caught:
        worker_client.act(run.id, [0.1, 0.2, 0.3])
    error = caught.value
    assert error.field == "observations"
    assert "observation_dim 4" in error.message, error.message


def test_a_nan_observation_names_its_index(worker_client: Client, run: pb.Run) -> None:
    with pytest.raises(InvalidArgument) as caught:
        worker_client.act(run.id, [[0.0, 0.0, 0.0, 0.0], [0.0, float("nan"), 0.0, 0.0]])
    assert caught.value.field == "observations[5]"


def test_an_unknown_run_is_not_found(worker_client: Client) -> None:
    with pytest.raises(NotFound) as caught:
        worker_client.get_run("run-that-does-not-exist")
    assert "run-that-does-not-exist" in caught.value.message
    assert caught.value.field == "run_id"


def test_a_bad_spec_names_the_field(admin: Client) -> None:
    with pytest.raises(InvalidArgument) as caught:
        admin.create_run({**CARTPOLE_RUN, "iterations": 0})
    assert caught.value.field == "spec.iterations"
    without_quota = {k: v for k, v in CARTPOLE_RUN.items() if k != "quota"}
    with pytest.raises(InvalidArgument) as caught:
        admin.create_run(without_quota)
    assert caught.value.field == "spec.quota"
    with pytest.raises(InvalidArgument) as caught:
        admin.create_run({**CARTPOLE_RUN, "learner": {"kind": "ridge"}})
    assert caught.value.field == "spec.learner" and "discrete" in caught.value.message


def test_a_typo_in_a_spec_dict_is_caught_before_sending(admin: Client) -> None:
    with pytest.raises(ValueError, match="iteratons"):
        admin.create_run({**CARTPOLE_RUN, "iteratons": 3})
    with pytest.raises(ValueError, match=r"learner\.kind"):
        admin.create_run({**CARTPOLE_RUN, "learner": {"kind": "svm"}})


def test_a_worker_refuses_an_environment_of_the_wrong_shape(worker_client: Client, run: pb.Run) -> None:
    with pytest.raises(ValueError, match="observation_dim 4"):
        Worker(worker_client, run.id, gym.make("Pendulum-v1"), lambda obs: 0).run()


def test_a_worker_refuses_an_expert_action_outside_the_space(worker_client: Client, run: pb.Run) -> None:
    with pytest.raises(ValueError, match=r"outside 0\.\.1"):
        Worker(worker_client, run.id, gym.make("CartPole-v1"), lambda obs: 7).run()


def test_local_inference_refuses_the_wrong_length(worker_client: Client, run: pb.Run) -> None:
    policy = worker_client.get_policy(run.id)
    with pytest.raises(ValueError, match="observations"):
        policy.act(np.zeros(3))
    assert policy.act(np.zeros(4)) == worker_client.act(run.id, np.zeros(4))[0]
