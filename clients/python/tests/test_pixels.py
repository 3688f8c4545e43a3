"""Pixels as gymnasium gives them: a uint8 RGB env under gymnasium's FrameStackObservation,
driven by the Python Worker, which sends each frame stack as bytes; the server stores them as
bytes, the CNN learns the expert, and local inference reads uint8 as b / 255 like Act."""

from __future__ import annotations

import sqlite3

import numpy as np

from apprentice_client import Client, LocalServer
from apprentice_client.policy import as_float32
from helpers import PIXEL_CNN, newest_is_red_expert, red_or_blue_stack, run_to_completion

DIM = 2 * 8 * 8 * 3


def test_a_uint8_frame_stack_env_is_sent_as_bytes_and_learned(
    server: LocalServer, admin: Client, worker_client: Client
) -> None:
    spec = {
        "name": "pixels-uint8",
        "algorithm": "dagger",
        "observation_dim": DIM,
        "action_space": {"discrete": {"n": 2}},
        "quota": {"steps": 600},
        "iterations": 1,
        "seed": 5,
        "learner": PIXEL_CNN,
    }
    run, _ = run_to_completion(admin, worker_client, spec, red_or_blue_stack(), newest_is_red_expert, batch_steps=100)

    # Each stored observation is a 4-byte marker and one byte a value: the worker sent bytes.
    with sqlite3.connect(f"file:{server.data_dir / 'apprentice.sqlite'}?mode=ro", uri=True) as db:
        key = db.execute("SELECT key FROM runs WHERE id = ?", (run.id,)).fetchone()[0]
        sizes = {row[0] for row in db.execute("SELECT length(observation) FROM steps WHERE run_key = ?", (key,))}
    assert sizes == {4 + DIM}

    policy = worker_client.get_policy(run.id)
    env = red_or_blue_stack()
    rng = np.random.default_rng(21)
    states = np.stack([env.reset(seed=int(s))[0].ravel() for s in rng.integers(0, 1 << 30, 100)])
    assert states.dtype == np.uint8
    labels = np.array([newest_is_red_expert(s) for s in states])
    local = policy.act_batch(states)
    remote = worker_client.act(run.id, states)  # as observation_bytes
    assert np.mean(local == remote) >= 0.98
    # uint8 means b / 255: the same as sending the floats.
    floats = as_float32(states)
    assert np.allclose(floats * 255.0, states)
    assert np.array_equal(worker_client.act(run.id, floats), remote)
    assert np.mean(remote == labels) >= 0.9, f"agreement with the expert {np.mean(remote == labels)}"


def test_the_cnn_settings_convert_to_the_proto_and_bad_keys_name_the_layer() -> None:
    from apprentice_client.spec import run_spec

    base = {"name": "s", "algorithm": "dagger", "observation_dim": DIM, "action_space": {"discrete": {"n": 2}}}
    spec = run_spec({**base, "learner": PIXEL_CNN})
    cnn = spec.learner.cnn
    assert (cnn.image_height, cnn.image_width, cnn.image_channels, cnn.frame_stack) == (8, 8, 3, 2)
    assert [(c.filters, c.kernel, c.stride) for c in cnn.conv] == [(6, 3, 1), (8, 3, 2)]
    assert list(cnn.dense) == [16, 8]
    bad = {**PIXEL_CNN, "conv": [{"filters": 4, "kernel": 3, "strides": 1}]}
    try:
        run_spec({**base, "learner": bad})
    except ValueError as error:
        assert "learner.conv[0]" in str(error) and "strides" in str(error)
    else:
        raise AssertionError("an unknown key of a layer is refused")
