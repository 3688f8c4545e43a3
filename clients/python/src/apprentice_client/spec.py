"""Run specifications from plain dicts.

:func:`run_spec` accepts the JSON of the HTTP API's ``POST /v1/runs`` (the form the main
README documents)::

    {
        "name": "cartpole-dagger",
        "observation_dim": 4,
        "action_space": {"discrete": {"n": 2}},
        "algorithm": "dagger",
        "beta": {"kind": "first_then_zero"},
        "learner": {"kind": "logistic", "l2": 0.001},
        "feature_map": {"kind": "identity"},
        "quota": {"episodes": 3},
        "iterations": 10,
        "seed": 1,
    }

and gives the ``apprentice.v1.RunSpec`` message ``Runs.CreateRun`` takes. Defaults are those of
the HTTP API, which the server applies to unset fields over gRPC too. A dict in
protobuf's own JSON mapping (``"algorithm": "ALGORITHM_DAGGER"``, ``"beta": {"firstThenZero":
{}}``) is read with ``google.protobuf.json_format`` instead. Unknown keys raise ``ValueError``
naming them.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from typing import Any, TypeVar

from google.protobuf import json_format

from ._proto import types_pb2 as pb

__all__ = ["run_spec", "action_space", "ALGORITHMS"]

_Value = TypeVar("_Value")

#: The algorithm names of the HTTP API and their enum values.
ALGORITHMS = {
    "bc": pb.ALGORITHM_BC,
    "dagger": pb.ALGORITHM_DAGGER,
    "forward": pb.ALGORITHM_FORWARD,
    "smile": pb.ALGORITHM_SMILE,
    "hg_dagger": pb.ALGORITHM_HG_DAGGER,
    "query_efficient": pb.ALGORITHM_QUERY_EFFICIENT,
    "dart": pb.ALGORITHM_DART,
    "mm": pb.ALGORITHM_MM,
    "filter": pb.ALGORITHM_FILTER,
    "guitar": pb.ALGORITHM_GUITAR,
    "bc_expert": pb.ALGORITHM_BC_EXPERT,
    "bc_mixed": pb.ALGORITHM_BC_MIXED,
}

_TOP_KEYS = {
    "live",
    "action_names",
    "observation_names",
    "name",
    "observation_dim",
    "action_space",
    "algorithm",
    "beta",
    "learner",
    "feature_map",
    "quota",
    "iterations",
    "seed",
    "environment",
    "evaluation_episodes",
    "labeling",
    "options",
    "ensemble",
    "online",
    "irl",
    "validation",
}


def _check_keys(where: str, given: Mapping[str, Any], allowed: set[str]) -> None:
    """Refuses a key ``allowed`` lacks, as the server does: ``spec.bta: unknown key; did you
    mean beta?`` (or the keys allowed, when none is close)."""
    unknown = sorted(set(given) - allowed)
    if unknown:
        key = unknown[0]
        meant = difflib.get_close_matches(str(key), sorted(allowed), n=1, cutoff=0.75)
        hint = f"did you mean {meant[0]}?" if meant else f"expected some of {', '.join(sorted(allowed))}"
        raise ValueError(f"{where}.{key}: unknown key; {hint}")


def _choice(field: str, given: Mapping[str, Any], key: str, default: str, choices: Mapping[str, _Value]) -> _Value:
    """``choices[given[key]]`` (or the default's), or a ``ValueError`` naming ``field``."""
    value = given.get(key, default)
    if value not in choices:
        raise ValueError(f"{field}: {value!r} is not one of {', '.join(choices)}")
    return choices[value]


def _kind(where: str, given: Mapping[str, Any], kinds: Mapping[str, set[str]]) -> str:
    kind: str | None = given.get("kind")
    if kind is None or kind not in kinds:
        raise ValueError(f"{where}.kind: {kind!r} is not one of {', '.join(kinds)}")
    _check_keys(where, given, kinds[kind] | {"kind"})
    return kind


def action_space(space: Mapping[str, Any] | pb.ActionSpace) -> pb.ActionSpace:
    """An ``ActionSpace`` from ``{"discrete": {"n": 2}}``, ``{"continuous": {"low": [...],
    "high": [...]}}`` or ``{"multi_discrete": {"nvec": [3, 2]}}`` (or a message, returned as is)."""
    if isinstance(space, pb.ActionSpace):
        return space
    _check_keys("action_space", space, {"discrete", "continuous", "multi_discrete"})
    if len(space) != 1:
        raise ValueError("action_space: set exactly one of discrete, continuous or multi_discrete")
    if "multi_discrete" in space:
        m = space["multi_discrete"]
        _check_keys("action_space.multi_discrete", m, {"nvec"})
        return pb.ActionSpace(multi_discrete=pb.MultiDiscreteSpace(nvec=[int(n) for n in m["nvec"]]))
    if "discrete" in space:
        d = space["discrete"]
        _check_keys("action_space.discrete", d, {"n"})
        return pb.ActionSpace(discrete=pb.DiscreteSpace(n=int(d["n"])))
    c = space["continuous"]
    _check_keys("action_space.continuous", c, {"low", "high"})
    return pb.ActionSpace(
        continuous=pb.ContinuousSpace(low=[float(v) for v in c["low"]], high=[float(v) for v in c["high"]])
    )


def _beta(beta: Mapping[str, Any]) -> pb.BetaSchedule:
    kind = _kind(
        "beta",
        beta,
        {
            "first_then_zero": set(),
            "constant": {"beta"},
            "exponential": {"p"},
            "linear": {"iterations"},
        },
    )
    if kind == "constant":
        return pb.BetaSchedule(constant=pb.ConstantBeta(beta=float(beta["beta"])))
    if kind == "exponential":
        return pb.BetaSchedule(exponential=pb.ExponentialBeta(p=float(beta["p"])))
    if kind == "linear":
        return pb.BetaSchedule(linear=pb.LinearBeta(iterations=int(beta["iterations"])))
    return pb.BetaSchedule(first_then_zero=pb.FirstThenZero())


_NEURAL_KEYS = {
    "hidden",
    "epochs",
    "batch_size",
    "learning_rate",
    "class_weighted",
    "image_height",
    "image_width",
    "image_channels",
    "frame_stack",
    "conv",
    "dense",
}


def _conv_layer(i: int, layer: Mapping[str, Any]) -> pb.ConvLayer:
    _check_keys(f"learner.conv[{i}]", layer, {"filters", "kernel", "stride"})
    return pb.ConvLayer(
        filters=int(layer.get("filters", 0)), kernel=int(layer.get("kernel", 0)), stride=int(layer.get("stride", 0))
    )


def _learner(learner: Mapping[str, Any]) -> pb.Learner:
    kind = _kind(
        "learner",
        learner,
        {
            "ridge": {"lambda", "standardize"},
            "logistic": {"l2", "epochs", "learning_rate", "seed", "class_weighted", "standardize"},
            "mlp": _NEURAL_KEYS,
            "cnn": _NEURAL_KEYS,
        },
    )
    if kind == "ridge":
        ridge = pb.RidgeLearner()
        if "lambda" in learner:
            setattr(ridge, "lambda", float(learner["lambda"]))
        if learner.get("standardize") is not None:
            ridge.standardize = bool(learner["standardize"])
        return pb.Learner(ridge=ridge)
    if kind == "logistic":
        logistic = pb.LogisticLearner(
            epochs=int(learner.get("epochs", 0)),
            learning_rate=float(learner.get("learning_rate", 0.0)),
            class_weighted=bool(learner.get("class_weighted", False)),
        )
        if learner.get("l2") is not None:
            logistic.l2 = float(learner["l2"])
        if learner.get("standardize") is not None:
            logistic.standardize = bool(learner["standardize"])
        return pb.Learner(logistic=logistic)
    neural = pb.NeuralLearner(
        hidden=[int(h) for h in learner.get("hidden", [])],
        epochs=int(learner.get("epochs", 0)),
        batch_size=int(learner.get("batch_size", 0)),
        learning_rate=float(learner.get("learning_rate", 0.0)),
        class_weighted=bool(learner.get("class_weighted", False)),
        image_height=int(learner.get("image_height", 0)),
        image_width=int(learner.get("image_width", 0)),
        image_channels=int(learner.get("image_channels", 0)),
        frame_stack=int(learner.get("frame_stack", 0)),
        conv=[_conv_layer(i, c) for i, c in enumerate(learner.get("conv", []))],
        dense=[int(d) for d in learner.get("dense", [])],
    )
    return pb.Learner(mlp=neural) if kind == "mlp" else pb.Learner(cnn=neural)


def _feature_map(feature_map: Mapping[str, Any]) -> pb.FeatureMapSpec:
    kind = _kind(
        "feature_map",
        feature_map,
        {"identity": set(), "random_fourier": {"features", "bandwidth", "seed"}, "polynomial": {"degree"}},
    )
    if kind == "polynomial":
        return pb.FeatureMapSpec(polynomial=pb.PolynomialSpec(degree=int(feature_map.get("degree", 2))))
    if kind == "random_fourier":
        return pb.FeatureMapSpec(
            random_fourier=pb.RandomFourierSpec(
                features=int(feature_map["features"]),
                bandwidth=float(feature_map["bandwidth"]),
                seed=int(feature_map.get("seed", 0)),
            )
        )
    return pb.FeatureMapSpec(identity=pb.IdentitySpec())


def _labeling(labeling: Mapping[str, Any]) -> pb.Labeling:
    _check_keys(
        "labeling",
        labeling,
        {"expert", "order", "fit_deadline_seconds", "webhook", "budget_per_iteration", "local_expert", "keep_frames"},
    )
    experts = {
        "worker": pb.EXPERT_KIND_WORKER,
        "human": pb.EXPERT_KIND_HUMAN,
        "webhook": pb.EXPERT_KIND_WEBHOOK,
    }
    orders = {
        "oldest_first": pb.QUEUE_ORDER_OLDEST_FIRST,
        "most_uncertain_first": pb.QUEUE_ORDER_MOST_UNCERTAIN_FIRST,
    }
    out = pb.Labeling(
        expert=_choice("labeling.expert", labeling, "expert", "worker", experts),
        order=_choice("labeling.order", labeling, "order", "oldest_first", orders),
    )
    if labeling.get("fit_deadline_seconds") is not None:
        out.fit_deadline_seconds = int(labeling["fit_deadline_seconds"])
    if labeling.get("budget_per_iteration") is not None:
        out.budget_per_iteration = int(labeling["budget_per_iteration"])
    out.local_expert = bool(labeling.get("local_expert", False))
    if labeling.get("keep_frames") is not None:
        out.keep_frames = int(labeling["keep_frames"])
    if labeling.get("webhook") is not None:
        hook = labeling["webhook"]
        _check_keys("labeling.webhook", hook, {"url", "batch", "timeout_ms"})
        out.webhook.CopyFrom(
            pb.Webhook(
                url=str(hook["url"]),
                batch=int(hook.get("batch", 0)),
                timeout_ms=int(hook.get("timeout_ms", 0)),
            )
        )
    return out


def _options(options: Mapping[str, Any]) -> pb.AlgorithmOptions:
    fields = {
        "smile_alpha": float,
        "forward_steps_per_part": int,
        "query_fraction": float,
        "query_window": int,
        "takeover_release": int,
        "dart_noise_scale": float,
    }
    _check_keys("options", options, set(fields))
    out = pb.AlgorithmOptions()
    for key, cast in fields.items():
        if options.get(key) is not None:
            setattr(out, key, cast(options[key]))
    return out


def _irl(irl: Mapping[str, Any]) -> pb.IrlOptions:
    _check_keys(
        "irl",
        irl,
        {
            "reward_update",
            "bound",
            "learning_rate",
            "expert_weight",
            "reward_class",
            "mlp_hidden",
            "rl",
            "psdp_steps_per_part",
            "ppo",
        },
    )
    updates = {
        "mirror_descent": pb.REWARD_UPDATE_MIRROR_DESCENT,
        "gradient_descent": pb.REWARD_UPDATE_GRADIENT_DESCENT,
    }
    classes = {"linear": pb.REWARD_CLASS_LINEAR, "mlp": pb.REWARD_CLASS_MLP}
    out = pb.IrlOptions(
        reward_update=_choice("irl.reward_update", irl, "reward_update", "mirror_descent", updates),
        reward_class=_choice("irl.reward_class", irl, "reward_class", "linear", classes),
        mlp_hidden=int(irl.get("mlp_hidden", 0)),
        monte_carlo_psdp=_choice("irl.rl", irl, "rl", "auto", {"auto": 0, "monte_carlo": 1}) == 1,
        psdp_steps_per_part=int(irl.get("psdp_steps_per_part", 0)),
    )
    for key in ("bound", "learning_rate", "expert_weight"):
        if irl.get(key) is not None:
            setattr(out, key, float(irl[key]))
    if irl.get("ppo") is not None:
        out.ppo.CopyFrom(_ppo(irl["ppo"]))
    return out


def _validation(validation: Mapping[str, Any]) -> pb.Validation:
    """``{"source": "workers", "metric": "crashes", "goal": "minimize"}``; every key optional
    (the source by default: the server with a built-in environment, the workers without)."""
    _check_keys("validation", validation, {"source", "metric", "goal"})
    sources = {"server": pb.VALIDATION_SOURCE_SERVER, "workers": pb.VALIDATION_SOURCE_WORKERS}
    goals = {"maximize": pb.VALIDATION_GOAL_MAXIMIZE, "minimize": pb.VALIDATION_GOAL_MINIMIZE}
    source = pb.VALIDATION_SOURCE_UNSPECIFIED
    if validation.get("source") is not None:
        source = _choice("validation.source", validation, "source", "", sources)
    return pb.Validation(
        source=source,
        metric=str(validation.get("metric") or ""),
        goal=_choice("validation.goal", validation, "goal", "maximize", goals),
    )


_PPO_COUNTS = ("updates", "steps_per_update", "segment", "epochs", "minibatch", "hidden")
_PPO_REALS = ("clip", "learning_rate", "gamma", "gae_lambda", "value_coefficient", "entropy_coefficient")


def _ppo(ppo: Mapping[str, Any]) -> pb.PpoOptions:
    _check_keys("irl.ppo", ppo, set(_PPO_COUNTS) | set(_PPO_REALS))
    counts = {key: int(ppo[key]) for key in _PPO_COUNTS if ppo.get(key) is not None}
    for key, value in counts.items():
        # Over the wire 0 means "the default"; the HTTP API refuses an explicit 0.
        if value < 1:
            raise ValueError(f"irl.ppo.{key}: {value} is not at least 1")
    out = pb.PpoOptions(**counts)
    for key in _PPO_REALS:
        if ppo.get(key) is not None:
            setattr(out, key, float(ppo[key]))
    return out


def _live(live: Mapping[str, Any]) -> pb.LiveSpec:
    """``live``: ``{"frames_per_second", "late_action": "hold" | "pause", "late_after_ms",
    "control_lost": "learner" | "pause", "help_uncertainty", "help_timeout_seconds"}``."""
    _check_keys(
        "live",
        live,
        {
            "frames_per_second",
            "late_action",
            "late_after_ms",
            "control_lost",
            "help_uncertainty",
            "help_timeout_seconds",
        },
    )
    out = pb.LiveSpec(
        late_action=_choice(
            "live.late_action",
            live,
            "late_action",
            "hold",
            {"hold": pb.LATE_ACTION_HOLD, "pause": pb.LATE_ACTION_PAUSE},
        ),
        control_lost=_choice(
            "live.control_lost",
            live,
            "control_lost",
            "learner",
            {"learner": pb.CONTROL_LOST_LEARNER, "pause": pb.CONTROL_LOST_PAUSE},
        ),
    )
    for key in ("frames_per_second", "late_after_ms", "help_timeout_seconds"):
        if live.get(key) is not None:
            setattr(out, key, int(live[key]))
    if live.get("help_uncertainty") is not None:
        out.help_uncertainty = float(live["help_uncertainty"])
    return out


def run_spec(spec: Mapping[str, Any] | pb.RunSpec) -> pb.RunSpec:
    """The ``RunSpec`` message for a dict in the HTTP API's JSON form (or in protobuf's JSON
    mapping), or the message itself.

    Raises:
        ValueError: an unknown key or kind, naming where it is.
    """
    if isinstance(spec, pb.RunSpec):
        return spec
    algorithm = spec.get("algorithm")
    if isinstance(algorithm, int) or (isinstance(algorithm, str) and algorithm.startswith("ALGORITHM_")):
        return json_format.ParseDict(dict(spec), pb.RunSpec())
    _check_keys("spec", spec, _TOP_KEYS)
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm: {algorithm!r} is not one of {', '.join(ALGORITHMS)}")
    out = pb.RunSpec(
        name=str(spec.get("name", "")),
        observation_dim=int(spec.get("observation_dim", 0)),
        algorithm=ALGORITHMS[algorithm],
        iterations=int(spec.get("iterations", 0)),
        seed=int(spec.get("seed", 0)),
        ensemble=int(spec.get("ensemble", 0)),
        online=bool(spec.get("online", False)),
    )
    if "action_space" in spec:
        out.action_space.CopyFrom(action_space(spec["action_space"]))
    if spec.get("beta") is not None:
        out.beta.CopyFrom(_beta(spec["beta"]))
    if spec.get("learner") is not None:
        out.learner.CopyFrom(_learner(spec["learner"]))
    if spec.get("feature_map") is not None:
        out.feature_map.CopyFrom(_feature_map(spec["feature_map"]))
    if spec.get("quota") is not None:
        quota = spec["quota"]
        _check_keys("quota", quota, {"episodes", "steps"})
        out.quota.CopyFrom(pb.Quota(episodes=int(quota.get("episodes", 0)), steps=int(quota.get("steps", 0))))
    if spec.get("environment") is not None:
        env = spec["environment"]
        _check_keys("environment", env, {"name", "seed", "horizon", "image"})
        out.environment.CopyFrom(
            pb.Environment(
                name=str(env.get("name", "")),
                seed=int(env.get("seed", 0)),
                horizon=int(env.get("horizon") or 0),
                image=int(env.get("image") or 0),
            )
        )
    if spec.get("evaluation_episodes") is not None:
        out.evaluation_episodes = int(spec["evaluation_episodes"])
    if spec.get("labeling") is not None:
        out.labeling.CopyFrom(_labeling(spec["labeling"]))
    if spec.get("options") is not None:
        out.options.CopyFrom(_options(spec["options"]))
    if spec.get("irl") is not None:
        out.irl.CopyFrom(_irl(spec["irl"]))
    if spec.get("validation") is not None:
        out.validation.CopyFrom(_validation(spec["validation"]))
    if spec.get("live") is not None:
        out.live.CopyFrom(_live(spec["live"]))
    out.action_names.extend(str(name) for name in spec.get("action_names") or [])
    out.observation_names.extend(str(name) for name in spec.get("observation_names") or [])
    return out
