"""Local numpy inference gives the server's actions (Policies.Act) on the same states, for
every policy structure, part kind, feature map and action space."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from apprentice_client import Client, LocalPolicy, LocalServer, Worker
from apprentice_client.policy import LinearPart
from conftest import ADMIN_TOKEN, cartpole_expert, pendulum_expert
from helpers import (
    PIXEL_CNN,
    BrightSide,
    TwoKnobs,
    bright_side_expert,
    http_policy,
    newest_is_red_expert,
    red_or_blue_stack,
    run_to_completion,
    two_knobs_expert,
)

CARTPOLE = {"observation_dim": 4, "action_space": {"discrete": {"n": 2}}}
PENDULUM = {"observation_dim": 3, "action_space": {"continuous": {"low": [-2.0], "high": [2.0]}}}
TWO_KNOBS = {"observation_dim": 2, "action_space": {"multi_discrete": {"nvec": [3, 2]}}}
RFF = {"kind": "random_fourier", "features": 32, "bandwidth": 1.5, "seed": 7}
SMALL_MLP = {"kind": "mlp", "hidden": [16, 16], "epochs": 5}

# name -> (environment, expert, spec fields, the structure and part kind it publishes)
CASES: dict[str, tuple[str, dict[str, Any], str, str]] = {
    "discrete-linear": ("cartpole", {"learner": {"kind": "logistic"}}, "single", "linear"),
    "discrete-linear-rff": ("cartpole", {"learner": {"kind": "logistic"}, "feature_map": RFF}, "single", "linear"),
    "discrete-mlp": ("cartpole", {"learner": SMALL_MLP}, "single", "mlp"),
    "continuous-linear": ("pendulum", {"learner": {"kind": "ridge", "lambda": 0.1}}, "single", "linear"),
    "continuous-linear-rff": (
        "pendulum",
        {"learner": {"kind": "ridge", "lambda": 0.1}, "feature_map": RFF},
        "single",
        "linear",
    ),
    "continuous-mlp": ("pendulum", {"learner": SMALL_MLP}, "single", "mlp"),
    "discrete-ensemble": ("cartpole", {"learner": {"kind": "logistic"}, "ensemble": 3}, "ensemble", "linear"),
    "continuous-ensemble-mlp": ("pendulum", {"learner": SMALL_MLP, "ensemble": 3}, "ensemble", "mlp"),
    "discrete-mixture": (
        "cartpole",
        {"algorithm": "smile", "learner": {"kind": "logistic"}, "iterations": 3},
        "mixture",
        "linear",
    ),
    "continuous-per-timestep": (
        "pendulum",
        {
            "algorithm": "forward",
            "learner": {"kind": "ridge"},
            "iterations": 3,
            "options": {"forward_steps_per_part": 20},
        },
        "per_timestep",
        "linear",
    ),
    # 121 inputs: the random Fourier dot products use all eight partial sums and a remainder.
    "discrete-linear-rff-wide": (
        "bright-side",
        {"learner": {"kind": "logistic"}, "feature_map": RFF},
        "single",
        "linear",
    ),
    # Input standardisation (on by default over random Fourier and polynomial features, asked
    # for over the identity), the polynomial map, and random Fourier features without it.
    "discrete-linear-identity-standardised": (
        "cartpole",
        {"learner": {"kind": "logistic", "standardize": True}},
        "single",
        "linear",
    ),
    "discrete-linear-polynomial": (
        "cartpole",
        {"learner": {"kind": "logistic"}, "feature_map": {"kind": "polynomial"}},
        "single",
        "linear",
    ),
    "continuous-linear-polynomial": (
        "pendulum",
        {"learner": {"kind": "ridge", "lambda": 0.1}, "feature_map": {"kind": "polynomial"}},
        "single",
        "linear",
    ),
    "continuous-linear-rff-raw": (
        "pendulum",
        {"learner": {"kind": "ridge", "lambda": 0.1, "standardize": False}, "feature_map": RFF},
        "single",
        "linear",
    ),
    "discrete-ensemble-rff": (
        "badly-scaled-cartpole",
        {"learner": {"kind": "logistic"}, "feature_map": RFF, "ensemble": 3},
        "ensemble",
        "linear",
    ),
    "discrete-mixture-rff": (
        "badly-scaled-cartpole",
        {"algorithm": "smile", "learner": {"kind": "logistic"}, "feature_map": RFF, "iterations": 3},
        "mixture",
        "linear",
    ),
    "continuous-per-timestep-polynomial": (
        "pendulum",
        {
            "algorithm": "forward",
            "learner": {"kind": "ridge"},
            "feature_map": {"kind": "polynomial"},
            "iterations": 3,
            "options": {"forward_steps_per_part": 20},
        },
        "per_timestep",
        "linear",
    ),
    # Multi-discrete actions (gymnasium's MultiDiscrete): one softmax per component.
    "multi-discrete-linear": ("two-knobs", {"learner": {"kind": "logistic"}}, "single", "linear"),
    "multi-discrete-linear-rff-ensemble": (
        "two-knobs",
        {"learner": {"kind": "logistic"}, "feature_map": RFF, "ensemble": 3},
        "ensemble",
        "linear",
    ),
    "multi-discrete-mixture": (
        "two-knobs",
        {"algorithm": "smile", "learner": {"kind": "logistic"}, "iterations": 3},
        "mixture",
        "linear",
    ),
    "multi-discrete-mlp": ("two-knobs", {"learner": SMALL_MLP}, "single", "mlp"),
    "discrete-cnn": (
        "bright-side",
        {"learner": {"kind": "cnn", "epochs": 3, "image_height": 11, "image_width": 11}},
        "single",
        "cnn",
    ),
    # uint8 RGB frames stacked twice (sent as bytes, read as b / 255), chosen layers, two
    # dense layers; the probes are uint8 too, so Act gets observation_bytes.
    "discrete-cnn-rgb-stack-uint8": ("red-or-blue", {"learner": PIXEL_CNN}, "single", "cnn"),
}


# CartPole's observation in badly matched units: the cart position in millimetres off an
# offset, the angle in thousandths of a radian.
BAD_SCALE = np.array([1000.0, 1.0, 0.001, 1.0], dtype=np.float32)
BAD_OFFSET = np.array([500.0, 0.0, 0.0, 0.0], dtype=np.float32)


def badly_scaled_cartpole() -> gym.Env[Any, Any]:
    return gym.wrappers.TransformObservation(
        gym.make("CartPole-v1"),
        lambda o: (o * BAD_SCALE + BAD_OFFSET).astype(np.float32),
        gym.spaces.Box(-np.inf, np.inf, (4,), np.float32),
    )


def badly_scaled_cartpole_expert(observation: np.ndarray) -> int:
    return cartpole_expert((np.asarray(observation) - BAD_OFFSET) / BAD_SCALE)


def environment(name: str) -> tuple[gym.Env[Any, Any], Callable[[np.ndarray], Any], dict[str, Any]]:
    if name == "cartpole":
        return gym.make("CartPole-v1"), cartpole_expert, CARTPOLE
    if name == "badly-scaled-cartpole":
        return badly_scaled_cartpole(), badly_scaled_cartpole_expert, CARTPOLE
    if name == "two-knobs":
        return TwoKnobs(), two_knobs_expert, TWO_KNOBS
    if name == "pendulum":
        return gym.make("Pendulum-v1"), pendulum_expert, PENDULUM
    if name == "red-or-blue":
        stacked = red_or_blue_stack()
        return stacked, newest_is_red_expert, {"observation_dim": 2 * 8 * 8 * 3, "action_space": {"discrete": {"n": 2}}}
    env = BrightSide()
    return (
        env,
        bright_side_expert,
        {"observation_dim": env.observation_space.shape[0], "action_space": {"discrete": {"n": 2}}},
    )


def probe_states(name: str, rng: np.random.Generator, n: int = 200) -> np.ndarray:
    """States spread over (and beyond) what the rollouts visit."""
    if name == "cartpole":
        return (rng.standard_normal((n, 4)) * [1.0, 1.5, 0.2, 1.5]).astype(np.float32)
    if name == "two-knobs":
        return rng.uniform(-1.2, 1.2, (n, 2)).astype(np.float32)
    if name == "badly-scaled-cartpole":
        raw = rng.standard_normal((n, 4)) * [1.0, 1.5, 0.2, 1.5]
        return (raw * BAD_SCALE + BAD_OFFSET).astype(np.float32)
    if name == "pendulum":
        angle = rng.uniform(-np.pi, np.pi, n)
        return np.stack([np.cos(angle), np.sin(angle), rng.uniform(-8, 8, n)], axis=1).astype(np.float32)
    if name == "red-or-blue":
        env = red_or_blue_stack()
        return np.stack([env.reset(seed=int(s))[0].ravel() for s in rng.integers(0, 1 << 30, n)])
    return np.stack([BrightSide().reset(seed=int(s))[0] for s in rng.integers(0, 1 << 30, n)])


@pytest.mark.parametrize("case", list(CASES))
def test_local_inference_equals_remote_act(
    case: str, server: LocalServer, admin: Client, worker_client: Client
) -> None:
    env_name, fields, structure, part_kind = CASES[case]
    env, expert, dims = environment(env_name)
    spec = {
        "name": f"inference-{case}",
        "algorithm": "dagger",
        "quota": {"episodes": 1},
        "iterations": 1,
        "seed": 3,
        **dims,
        **fields,
    }
    run, _ = run_to_completion(admin, worker_client, spec, env, expert, batch_steps=128)
    policy = worker_client.get_policy(run.id)
    assert policy.version == spec["iterations"] + 1
    assert policy.structure == structure
    assert all(type(p).__name__.lower().startswith(part_kind) for p in policy.parts)

    rng = np.random.default_rng(11)
    states = probe_states(env_name, rng)
    # t picks Forward Training's part, the draw SMILe's; other policies ignore both.
    for t, draw in [(0, 0.0), (25, 0.35), (45, 0.7), (300, 0.999)]:
        local = policy.act_batch(states, t=t, draw=draw)
        remote = worker_client.act(run.id, states, t=t, draw=draw)
        assert local.shape == remote.shape
        if part_kind == "cnn":
            # The server's convolutions are BLAS products: equal up to float32 rounding.
            assert np.mean(local == remote) >= 0.98, f"t={t} draw={draw}"
        else:
            assert np.array_equal(local, remote), (
                f"t={t} draw={draw}: {local[local != remote][:5]} vs {remote[local != remote][:5]}"
            )
        # One state at a time gives the same as the batch.
        assert np.array_equal(np.asarray(policy.act(states[0], t=t, draw=draw)), local[0])

    # The HTTP JSON of the same version evaluates the same.
    from_json = LocalPolicy.from_json(http_policy(server, ADMIN_TOKEN, run.id))
    assert np.array_equal(from_json.act_batch(states, t=25, draw=0.35), policy.act_batch(states, t=25, draw=0.35))

    # Linear parts standardise exactly when the run does, with numbers fitted on its data.
    if part_kind == "linear":
        learner = admin.get_run(run.id).spec.learner
        standardizes = learner.ridge.standardize if learner.HasField("ridge") else learner.logistic.standardize
        for part in policy.parts:
            assert isinstance(part, LinearPart)
            fm = part.feature_map
            assert (fm.input_mean is not None) is standardizes, case
            if fm.input_mean is not None and fm.input_scale is not None:
                assert fm.input_mean.shape == fm.input_scale.shape == (policy.input_dim,)
                assert np.all(fm.input_scale > 0) and not np.all(fm.input_scale == 1.0)
        if structure == "mixture" and standardizes:
            # Each part is fitted fresh on its own iteration's data, with its own numbers.
            means = {
                tuple(np.asarray(p.feature_map.input_mean).tolist()) for p in policy.parts if isinstance(p, LinearPart)
            }
            assert len(means) == len(policy.parts)


def test_the_initial_policy_acts_like_the_server(admin: Client, worker_client: Client) -> None:
    """Version 1, before any data: all weights zero (action 0, or the clipped 0)."""
    run = admin.create_run(
        {"name": "initial", "algorithm": "dagger", "quota": {"episodes": 1}, "iterations": 1, **PENDULUM}
    )
    policy = worker_client.get_policy(run.id)
    states = probe_states("pendulum", np.random.default_rng(0), 20)
    assert policy.version == 1
    assert np.array_equal(policy.act_batch(states), worker_client.act(run.id, states))
    assert np.array_equal(policy.act_batch(states), np.zeros((20, 1), dtype=np.float32))


@pytest.mark.parametrize("inputs", [3, 8, 19])
def test_random_fourier_dot_products_are_summed_as_the_server_documents(inputs: int) -> None:
    """Eight partial sums over j = r mod 8, added pairwise, plus the in-order sum of the rest
    (src/learn/features.rs), checked against the formula written out in plain floats."""
    from apprentice_client.policy import _lane_dots

    rng = np.random.default_rng(inputs)
    omega = rng.standard_normal((5, inputs)) * 1e3
    x = rng.standard_normal((4, inputs)) * 1e-3
    whole = inputs - inputs % 8
    for b in range(4):
        for k in range(5):
            partial = [-0.0] * 8
            for j in range(whole):
                partial[j % 8] += float(omega[k, j]) * float(x[b, j])
            p = partial
            expected = ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7]))
            rest = -0.0
            for j in range(whole, inputs):
                rest += float(omega[k, j]) * float(x[b, j])
            expected += rest
            assert _lane_dots(omega, x)[b, k] == expected


def test_a_multi_discrete_learner_follows_the_expert_and_the_worker_names_a_bad_component(
    admin: Client, worker_client: Client
) -> None:
    spec = {
        "name": "two-knobs",
        "algorithm": "dagger",
        "quota": {"episodes": 4},
        "iterations": 2,
        "seed": 5,
        "learner": {"kind": "logistic"},
        **TWO_KNOBS,
    }
    run, _ = run_to_completion(admin, worker_client, spec, TwoKnobs(), two_knobs_expert)
    policy = worker_client.get_policy(run.id)
    assert policy.action_space.nvec == (3, 2)
    states = probe_states("two-knobs", np.random.default_rng(2))
    expert = np.stack([two_knobs_expert(s) for s in states])
    actions = policy.act_batch(states)
    assert actions.shape == (len(states), 2) and actions.dtype == np.int64
    assert np.mean(np.all(actions == expert, axis=1)) > 0.9
    action = policy.act(states[0])
    assert isinstance(action, np.ndarray) and action.tolist() == actions[0].tolist()
    p = policy.probabilities(states[:3])
    assert np.allclose(p[:, :3].sum(axis=1), 1.0) and np.allclose(p[:, 3:].sum(axis=1), 1.0)

    # An expert that sets knob 1 to 2 (of 2) is stopped before anything is sent.
    second = admin.create_run({**spec, "name": "two-knobs-bad"})
    with pytest.raises(ValueError, match="component 1"):
        Worker(worker_client, second.id, TwoKnobs(), lambda obs: np.array([0, 2])).run(max_episodes=1)
    assert admin.get_run(second.id).steps == 0
