"""A version exported as ONNX (``Policies.GetPolicyOnnx``), run by onnxruntime, takes the
actions the server's ``Policies.Act`` takes, for every structure, part kind and action space;
and the README's ONNX Runtime example runs as written."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from apprentice_client import AsyncClient, Client, LocalServer, NotFound
from conftest import WORKER_TOKEN, cartpole_expert
from helpers import run_to_completion
from test_inference import CARTPOLE, CASES, environment, probe_states

# A case of test_inference for each structure, part kind, feature map and action space.
ONNX_CASES = [
    "discrete-linear-rff-wide",
    "continuous-linear-polynomial",
    "continuous-linear-rff",
    "discrete-ensemble-rff",
    "continuous-ensemble-mlp",
    "discrete-mixture-rff",
    "continuous-per-timestep-polynomial",
    "multi-discrete-linear-rff-ensemble",
    "multi-discrete-mixture",
    "multi-discrete-mlp",
    "discrete-cnn",
    "discrete-cnn-rgb-stack-uint8",
]

REPO_README = Path(__file__).resolve().parents[3] / "README.md"


@pytest.mark.parametrize("case", ONNX_CASES)
def test_the_onnx_model_acts_as_the_server_does(case: str, admin: Client, worker_client: Client) -> None:
    env_name, fields, structure, part_kind = CASES[case]
    env, expert, dims = environment(env_name)
    spec = {
        "name": f"onnx-{case}",
        "algorithm": "dagger",
        "quota": {"episodes": 1},
        "iterations": 1,
        "seed": 3,
        **dims,
        **fields,
    }
    run, _ = run_to_completion(admin, worker_client, spec, env, expert, batch_steps=128)
    session = ort.InferenceSession(worker_client.policy_onnx(run.id))
    inputs = {i.name: i for i in session.get_inputs()}
    states = probe_states(env_name, np.random.default_rng(11), n=250)
    pixels = states.dtype == np.uint8
    assert inputs["observation"].type == ("tensor(uint8)" if pixels else "tensor(float)")
    assert set(inputs) == {"observation"} | {"per_timestep": {"t"}, "mixture": {"draw"}}.get(structure, set())
    outputs = [o.name for o in session.get_outputs()]
    assert outputs == (["action"] if "continuous" in case else ["action", "probabilities"])

    n = len(states)
    for t, draw in [(0, 0.0), (25, 0.35), (45, 0.7), (300, 0.999)]:
        feed: dict[str, np.ndarray] = {"observation": states}
        if "t" in inputs:
            feed["t"] = np.full(n, t, dtype=np.int64)
        if "draw" in inputs:
            feed["draw"] = np.full(n, draw, dtype=np.float64)
        action = session.run(None, feed)[0]
        remote = worker_client.act(run.id, states, t=t, draw=draw)
        assert action.shape == remote.shape and action.dtype == remote.dtype, (action.shape, remote.shape)
        if part_kind == "cnn":
            # Convolutions summed in another order than the server's: equal to float32 rounding.
            assert np.mean(action == remote) >= 0.98, f"t={t} draw={draw}"
        elif action.dtype == np.float32:
            assert np.max(np.abs(action - remote)) <= 1e-5, f"t={t} draw={draw}"
        else:
            assert np.array_equal(action, remote), f"t={t} draw={draw}: {np.mean(action == remote)}"

    # The probabilities are the local policy's.
    if "probabilities" in outputs:
        local = worker_client.get_policy(run.id)
        feed = {"observation": states}
        if "t" in inputs:
            feed["t"] = np.full(n, 25, dtype=np.int64)
        if "draw" in inputs:
            feed["draw"] = np.full(n, 0.35, dtype=np.float64)
        probabilities = session.run(["probabilities"], feed)[0]
        want = local.probabilities(states, t=25, draw=0.35)
        assert np.allclose(probabilities, want, atol=1e-5 if part_kind == "cnn" else 1e-6)


def test_the_model_file_names_no_missing_version_and_the_input_can_be_chosen(
    admin: Client, worker_client: Client, tmp_path: Path
) -> None:
    run = admin.create_run(
        {"name": "onnx-initial", "algorithm": "dagger", "quota": {"episodes": 1}, "iterations": 1, **CARTPOLE}
    )
    path = worker_client.save_policy_onnx(run.id, tmp_path / "policy.onnx", observation="uint8")
    assert [p.name for p in tmp_path.iterdir()] == ["policy.onnx"]
    session = ort.InferenceSession(str(path))
    assert session.get_inputs()[0].type == "tensor(uint8)"
    # Version 1 (all weights zero) takes action 0 with probabilities one half each.
    action, probabilities = session.run(None, {"observation": np.full((3, 4), 200, dtype=np.uint8)})
    assert action.tolist() == [0, 0, 0] and np.allclose(probabilities, 0.5)
    with pytest.raises(NotFound, match="version"):
        worker_client.policy_onnx(run.id, version=5)
    with pytest.raises(ValueError, match="observation"):
        worker_client.policy_onnx(run.id, observation="float16")


def test_the_async_client_fetches_and_saves_the_same_model(
    admin: Client, worker_client: Client, server: LocalServer, tmp_path: Path
) -> None:
    run = admin.create_run(
        {"name": "onnx-async", "algorithm": "dagger", "quota": {"episodes": 1}, "iterations": 1, **CARTPOLE}
    )

    async def main() -> tuple[bytes, Path]:
        async with AsyncClient(server.grpc_address, token=WORKER_TOKEN) as client:
            with pytest.raises(NotFound, match="version"):
                await client.policy_onnx(run.id, version=5)
            model = await client.policy_onnx(run.id, observation="float32")
            return model, await client.save_policy_onnx(run.id, tmp_path / "async.onnx")

    model, path = asyncio.run(main())
    assert model == worker_client.policy_onnx(run.id, observation="float32")
    assert path.read_bytes() == worker_client.policy_onnx(run.id)
    assert [p.name for p in tmp_path.iterdir()] == ["async.onnx"]


def readme_example() -> str:
    text = REPO_README.read_text()
    match = re.search(r"<!-- snippet: onnx[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert match, "the README lost its ONNX Runtime example"
    return match.group(1)


def test_the_readme_onnx_example_runs_and_prints_the_servers_actions(
    admin: Client, worker_client: Client, tmp_path: Path
) -> None:
    if not REPO_README.is_file():
        pytest.skip("not inside the repository (an sdist)")
    example = readme_example()
    assert len(example.rstrip("\n").splitlines()) <= 10
    env, _, _ = environment("cartpole")
    spec = {
        "name": "onnx-readme",
        "algorithm": "dagger",
        "quota": {"episodes": 1},
        "iterations": 1,
        "learner": {"kind": "logistic"},
        **CARTPOLE,
    }
    run, _ = run_to_completion(admin, worker_client, spec, env, cartpole_expert)
    worker_client.save_policy_onnx(run.id, tmp_path / "policy.onnx")
    (tmp_path / "example.py").write_text(example)
    done = subprocess.run(
        [sys.executable, "example.py"], cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 0, done.stderr
    printed = re.search(r"^actions: (\[.*\])$", done.stdout, re.M)
    assert printed, done.stdout
    states = np.random.default_rng(0).normal(size=(8, 4)).astype(np.float32)
    assert json.loads(printed.group(1)) == worker_client.act(run.id, states).tolist()
