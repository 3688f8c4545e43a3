"""Run specs from dicts mean what the HTTP API's JSON means, and local action rules match the
server's on hand-made policies (ties, NaN, clipping)."""

from __future__ import annotations

import json
import math
import urllib.request
from typing import Any

import numpy as np
import pytest

from apprentice_client import Client, LocalPolicy, LocalServer, run_spec
from apprentice_client import types as pb
from conftest import ADMIN_TOKEN

SPECS: list[dict[str, Any]] = [
    {
        "name": "spec-dagger-rff",
        "observation_dim": 6,
        "action_space": {"continuous": {"low": [-1, 0], "high": [1, 1]}},
        "algorithm": "dagger",
        "beta": {"kind": "exponential", "p": 0.5},
        "learner": {"kind": "ridge", "lambda": 0.25},
        "feature_map": {"kind": "random_fourier", "features": 16, "bandwidth": 2.0, "seed": 3},
        "quota": {"episodes": 2, "steps": 100},
        "iterations": 7,
        "seed": 11,
        "ensemble": 2,
        "labeling": {
            "expert": "human",
            "order": "oldest_first",
            "budget_per_iteration": 50,
            "fit_deadline_seconds": 30,
            # beta_1 = 1: the workers' own expert drives while people label.
            "local_expert": True,
        },
    },
    {
        "name": "spec-hg-mlp",
        "observation_dim": 4,
        "action_space": {"discrete": {"n": 3}},
        "algorithm": "hg_dagger",
        "learner": {
            "kind": "mlp",
            "hidden": [32],
            "epochs": 4,
            "batch_size": 16,
            "learning_rate": 0.01,
            "class_weighted": True,
        },
        "quota": {"steps": 300},
        "iterations": 4,
        "options": {"takeover_release": 3},
    },
    {
        "name": "spec-guitar",
        "observation_dim": 5,
        "action_space": {"discrete": {"n": 4}},
        "algorithm": "guitar",
        "learner": {"kind": "logistic", "l2": 0.01, "epochs": 50},
        "quota": {"episodes": 1},
        "iterations": 3,
        "irl": {
            "reward_update": "gradient_descent",
            "bound": 2.0,
            "learning_rate": 0.5,
            "expert_weight": 0.3,
            "reward_class": "mlp",
            "mlp_hidden": 16,
            "rl": "monte_carlo",
            "psdp_steps_per_part": 2,
        },
    },
    {
        "name": "spec-guitar-ppo",
        "observation_dim": 2,
        "action_space": {"continuous": {"low": [-1, -1], "high": [1, 1]}},
        "algorithm": "guitar",
        "learner": {"kind": "ridge"},
        "quota": {"episodes": 1},
        "iterations": 2,
        "environment": {"name": "reach", "seed": 4},
        "irl": {
            "ppo": {
                "updates": 3,
                "steps_per_update": 512,
                "segment": 20,
                "epochs": 4,
                "minibatch": 32,
                "clip": 0.2,
                "learning_rate": 0.0003,
                "gamma": 0.95,
                "gae_lambda": 0.9,
                "hidden": 32,
                "value_coefficient": 1.0,
                "entropy_coefficient": 0.01,
            }
        },
    },
    {
        "name": "spec-polynomial-standardised",
        "observation_dim": 3,
        "action_space": {"continuous": {"low": [-1], "high": [1]}},
        "algorithm": "dagger",
        "learner": {"kind": "ridge", "lambda": 0.5, "standardize": True},
        "feature_map": {"kind": "polynomial", "degree": 2},
        "quota": {"episodes": 1},
        "iterations": 2,
    },
    {
        "name": "spec-rff-raw",
        "observation_dim": 4,
        "action_space": {"discrete": {"n": 3}},
        "algorithm": "dagger",
        "learner": {"kind": "logistic", "standardize": False},
        "feature_map": {"kind": "random_fourier", "features": 8, "bandwidth": 1.0, "seed": 2},
        "quota": {"episodes": 1},
        "iterations": 2,
    },
    {
        "name": "spec-smile-defaults",
        "observation_dim": 2,
        "action_space": {"discrete": {"n": 2}},
        "algorithm": "smile",
        "learner": {"kind": "logistic"},
        "quota": {"episodes": 1},
        "iterations": 2,
        "options": {"smile_alpha": 0.5},
    },
]


@pytest.mark.parametrize("spec", SPECS, ids=[s["name"] for s in SPECS])
def test_a_dict_creates_the_same_run_as_the_http_api(spec: dict[str, Any], server: LocalServer, admin: Client) -> None:
    request = urllib.request.Request(
        f"{server.http_url}/v1/runs",
        data=json.dumps(spec).encode(),
        headers={"authorization": f"Bearer {ADMIN_TOKEN}", "content-type": "application/json"},
        method="POST",
    )
    with urllib.request.urlopen(request, timeout=10) as response:
        over_http = json.load(response)["id"]
    over_grpc = admin.create_run(spec).id
    assert admin.get_run(over_grpc).spec == admin.get_run(over_http).spec


@pytest.mark.parametrize(
    "feature_map, learner, expected",
    [
        # Unset: on over random Fourier and polynomial features, off over the identity.
        ({"kind": "random_fourier", "features": 8, "bandwidth": 1.0}, {"kind": "logistic"}, True),
        ({"kind": "polynomial"}, {"kind": "logistic"}, True),
        ({"kind": "identity"}, {"kind": "logistic"}, False),
        ({"kind": "identity"}, {"kind": "logistic", "standardize": True}, True),
        ({"kind": "polynomial"}, {"kind": "logistic", "standardize": False}, False),
    ],
)
def test_the_run_says_whether_it_standardises(
    feature_map: dict[str, Any], learner: dict[str, Any], expected: bool, admin: Client
) -> None:
    run = admin.create_run(
        {
            "name": "standardize-default",
            "observation_dim": 3,
            "action_space": {"discrete": {"n": 2}},
            "algorithm": "dagger",
            "learner": learner,
            "feature_map": feature_map,
            "quota": {"episodes": 1},
            "iterations": 1,
        }
    )
    stored = admin.get_run(run.id).spec.learner.logistic
    assert stored.HasField("standardize") and stored.standardize is expected
    if feature_map["kind"] == "polynomial":
        assert admin.get_run(run.id).spec.feature_map.polynomial.degree == 2


def test_protobufs_own_json_mapping_is_accepted() -> None:
    spec = run_spec(
        {
            "name": "x",
            "observationDim": 2,
            "algorithm": "ALGORITHM_BC",
            "beta": {"firstThenZero": {}},
            "actionSpace": {"discrete": {"n": 2}},
            "quota": {"episodes": 1},
            "iterations": 1,
        }
    )
    assert spec.algorithm == pb.ALGORITHM_BC and spec.observation_dim == 2
    assert run_spec(spec) is spec


def constant_policy(structure: str, values: list[list[float]], space: pb.ActionSpace, **fields: Any) -> LocalPolicy:
    """Parts with scores W phi(x) = the bias column: part j scores values[j] whatever x."""
    parts = []
    for v in values:
        weights = [w for row in v for w in (0.0, row)]  # phi = [x, 1]
        parts.append(
            pb.PolicyPart(
                linear=pb.LinearPart(
                    feature_map=pb.FeatureMap(input_dim=1, identity=pb.IdentityFeatures()),
                    outputs=len(v),
                    features=2,
                    weights=weights,
                )
            )
        )
    structures = {
        "single": pb.POLICY_STRUCTURE_SINGLE,
        "ensemble": pb.POLICY_STRUCTURE_ENSEMBLE,
        "mixture": pb.POLICY_STRUCTURE_MIXTURE,
        "per_timestep": pb.POLICY_STRUCTURE_PER_TIMESTEP,
    }
    return LocalPolicy.from_proto(pb.Policy(action_space=space, structure=structures[structure], parts=parts, **fields))


DISCRETE3 = pb.ActionSpace(discrete=pb.DiscreteSpace(n=3))
BOX = pb.ActionSpace(continuous=pb.ContinuousSpace(low=[-1.0], high=[1.0]))


def test_discrete_ties_go_to_the_lowest_index_and_nan_loses() -> None:
    assert constant_policy("single", [[1.0, 3.0, 3.0]], DISCRETE3).act([0.0]) == 1
    assert constant_policy("single", [[math.nan, 0.5, 0.2]], DISCRETE3).act([0.0]) == 1
    # As action_from_scores in src/learn/model.rs: a NaN best is replaced by every next index.
    assert constant_policy("single", [[math.nan, math.nan, math.nan]], DISCRETE3).act([0.0]) == 2


def test_continuous_actions_are_clipped_and_nan_becomes_the_lower_bound() -> None:
    assert np.asarray(constant_policy("single", [[5.0]], BOX).act([0.0])).tolist() == [1.0]
    assert np.asarray(constant_policy("single", [[0.25]], BOX).act([0.0])).tolist() == [0.25]
    policy = constant_policy("single", [[0.0]], BOX)
    assert np.asarray(policy.act([math.nan])).tolist() == [-1.0]


def test_structures_pick_their_parts() -> None:
    mixture = constant_policy("mixture", [[-0.5], [0.5]], BOX, mixture_weights=[0.25, 0.75])
    assert [float(np.asarray(mixture.act([0.0], draw=d))[0]) for d in (0.1, 0.3, 0.99)] == [-0.5, 0.5, 0.5]
    timed = constant_policy("per_timestep", [[-0.5], [0.0], [0.5]], BOX, steps_per_part=2)
    assert [float(np.asarray(timed.act([0.0], t=t))[0]) for t in range(8)] == [-0.5, -0.5, 0.0, 0.0, 0.5, 0.5, 0.5, 0.5]
    # Members clipped first (5 -> 1), then averaged: (-0.5 + 1) / 2.
    ensemble = constant_policy("ensemble", [[-0.5], [5.0]], BOX)
    assert float(np.asarray(ensemble.act([0.0]))[0]) == 0.25
    assert ensemble.disagreement([0.0]) == pytest.approx(0.75**2 / 4)
    votes = constant_policy("ensemble", [[0.0, 2.0, 0.0], [3.0, 0.0, 0.0]], DISCRETE3)
    assert votes.act([0.0]) == 0  # mean softmax: 0.51 for action 0 against 0.42 for action 1
    assert np.allclose(votes.probabilities([0.0]).sum(), 1.0)


@pytest.mark.parametrize(
    "irl, field",
    [
        ({"rl": "montecarlo"}, "irl.rl"),
        ({"reward_class": "deep"}, "irl.reward_class"),
        ({"ppo": {"updates": 0}}, "irl.ppo.updates"),
        ({"ppo": {"clip_range": 0.2}}, "irl.ppo"),
    ],
)
def test_bad_irl_settings_name_their_field(irl: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        run_spec(
            {
                "name": "x",
                "observation_dim": 2,
                "algorithm": "guitar",
                "action_space": {"discrete": {"n": 2}},
                "quota": {"episodes": 1},
                "iterations": 1,
                "irl": irl,
            }
        )


def test_a_beta_part_must_match_the_action_space() -> None:
    network = pb.MlpPart(
        layers=[pb.DenseLayer(inputs=1, outputs=3, weights=[0.0] * 3, bias=[0.0] * 3)],
        input_mean=[0.0],
        input_scale=[1.0],
    )
    beta = pb.PolicyPart(beta=pb.BetaPart(network=network, low=[-1.0], high=[1.0]))
    policy = LocalPolicy.from_proto(pb.Policy(action_space=BOX, structure=pb.POLICY_STRUCTURE_SINGLE, parts=[beta]))
    # All outputs 0: alpha = beta = 1 + ln 2, whose mean is the middle of the box.
    assert np.asarray(policy.act([0.3])).tolist() == [0.0]
    wider = pb.ActionSpace(continuous=pb.ContinuousSpace(low=[-2.0], high=[2.0]))
    with pytest.raises(ValueError, match="bounds"):
        LocalPolicy.from_proto(pb.Policy(action_space=wider, structure=pb.POLICY_STRUCTURE_SINGLE, parts=[beta]))
