"""The aggregated dataset as a LeRobotDataset: `apprentice export dataset` writes the v3 layout
and pyarrow reads it with lerobot's columns and apprentice's; a dataset written the way lerobot
writes one (pyarrow, fixed-size lists) comes back in with `apprentice import dataset`."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from apprentice_client import Client, LocalServer
from conftest import ADMIN_TOKEN, cartpole_expert
from helpers import run_to_completion

CARTPOLE = {
    "name": "cartpole-export",
    "algorithm": "dagger",
    "observation_dim": 4,
    "action_space": {"discrete": {"n": 2}},
    "environment": {"name": "cartpole"},
    "quota": {"steps": 300},
    "iterations": 1,
    "seed": 3,
}


def apprentice(binary: Path, server: LocalServer, *args: str) -> subprocess.CompletedProcess[str]:
    """Runs an `apprentice` client command against `server` with the admin token."""
    env = {**os.environ, "APPRENTICE_TOKEN": ADMIN_TOKEN}
    return subprocess.run(
        [str(binary), *args, "--server", server.grpc_url],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_pyarrow_reads_the_export_with_lerobots_columns(
    binary: Path, server: LocalServer, admin: Client, worker_client: Client, tmp_path: Path
) -> None:
    env = gym.make("CartPole-v1")
    run, _ = run_to_completion(admin, worker_client, CARTPOLE, env, cartpole_expert, batch_steps=100)
    out = tmp_path / "cartpole"
    done = apprentice(binary, server, "export", "dataset", "--run", run.id, "--out", str(out))
    assert done.returncode == 0, done.stderr

    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 50  # cartpole's tau = 0.02 s
    frames, episodes = info["total_frames"], info["total_episodes"]
    assert frames >= 300 and episodes >= 1
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [4], "names": None}
    assert info["features"]["action"]["dtype"] == "int64"

    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == frames
    for column in [
        "observation.state",
        "action",
        "episode_index",
        "frame_index",
        "index",
        "timestamp",
        "next.done",
        "task_index",
        "executed_action",
        "beta",
        "policy_version",
        "iteration",
        "labeled",
    ]:
        assert column in data.column_names, column
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 4)
    index = data.column("index").to_numpy()
    assert np.array_equal(index, np.arange(frames))
    # Each episode's frames are together and counted from 0, its timestamps frame_index / fps.
    episode = data.column("episode_index").to_numpy()
    frame = data.column("frame_index").to_numpy()
    assert np.all(np.diff(episode) >= 0)
    starts = np.flatnonzero(np.diff(episode, prepend=-1))
    assert np.all(frame[starts] == 0)
    assert np.allclose(data.column("timestamp").to_numpy(), frame / 50.0)
    # Every CartPole step was labeled by the worker's expert: the action is its label.
    assert all(data.column("labeled").to_pylist())
    states = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False))
    labels = [cartpole_expert(s) for s in states]
    assert data.column("action").to_pylist() == labels

    meta = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert meta.num_rows == episodes
    assert sum(meta.column("length").to_pylist()) == frames
    assert meta.column("dataset_to_index").to_pylist()[-1] == frames
    assert "stats/observation.state/q99" in meta.column_names
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks.column("task").to_pylist() == ["cartpole-export"]
    pandas = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas["index_columns"] == ["task"]  # how lerobot's pandas reads it, as the index
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats["observation.state"]["count"] == [frames]
    assert np.allclose(stats["observation.state"]["mean"], states.mean(axis=0), atol=1e-5)
    assert np.allclose(stats["observation.state"]["std"], states.std(axis=0), atol=1e-5)

    # A second export into the same folder is refused, naming --out.
    again = apprentice(binary, server, "export", "dataset", "--run", run.id, "--out", str(out))
    assert again.returncode != 0 and "--out" in again.stderr


def write_lerobot_dataset(root: Path, states: np.ndarray, actions: list[int], lengths: list[int]) -> None:
    """A LeRobotDataset's data file as lerobot writes it with the `datasets` library: fixed-size
    lists, int64 indices, and a column apprentice does not know."""
    episode = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.concatenate([np.arange(n) for n in lengths])
    effort = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(2 * len(actions)), pa.float32()), 2)
    table = pa.table(
        {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(states.ravel(), pa.float32()), 4),
            "action": pa.array(actions, pa.int64()),
            "timestamp": pa.array(frame / 30.0, pa.float32()),
            "frame_index": pa.array(frame, pa.int64()),
            "episode_index": pa.array(episode, pa.int64()),
            "index": pa.array(np.arange(len(actions)), pa.int64()),
            "task_index": pa.array(np.zeros(len(actions), dtype=np.int64)),
            "observation.effort": effort,
        }
    )
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")


def test_a_lerobot_dataset_imports_as_expert_demonstrations(
    binary: Path, server: LocalServer, admin: Client, tmp_path: Path
) -> None:
    run = admin.create_run({**CARTPOLE, "name": "cartpole-import", "algorithm": "bc"})
    rng = np.random.default_rng(8)
    lengths = [40, 25, 35]
    states = rng.uniform(-0.2, 0.2, size=(sum(lengths), 4)).astype(np.float32)
    actions = [cartpole_expert(s) for s in states]
    root = tmp_path / "so100-demos"
    write_lerobot_dataset(root, states, actions, lengths)
    done = apprentice(binary, server, "import", "dataset", "--run", run.id, "--kind", "expert", str(root))
    assert done.returncode == 0, done.stderr
    datasets: list[Any] = admin.list_datasets(run.id)
    assert [(d.name, d.transitions, d.episodes) for d in datasets] == [("so100-demos", 100, 3)]

    # Observations of another width are refused, naming the column; nothing is stored.
    wide = tmp_path / "wide"
    (wide / "data" / "chunk-000").mkdir(parents=True)
    table = pa.table(
        {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(30), pa.float32()), 3),
            "action": pa.array(np.zeros(10, dtype=np.int64)),
            "episode_index": pa.array(np.zeros(10, dtype=np.int64)),
            "frame_index": pa.array(np.arange(10), pa.int64()),
        }
    )
    pq.write_table(table, wide / "data" / "chunk-000" / "file-000.parquet")
    refused = apprentice(binary, server, "import", "dataset", "--run", run.id, "--kind", "expert", str(wide))
    assert refused.returncode != 0
    assert "observation.state: 3 values a frame" in refused.stderr, refused.stderr
    assert len(admin.list_datasets(run.id)) == 1
