"""What the people who label a run see: frames of the environment and the actions' names.

A worker asked for frames (``Worker(..., frames=True)``) renders the environment
(``render_mode="rgb_array"``) at every step that waits for a person's label and sends the
picture with the step, encoded once as PNG by :func:`encode_png` (zlib from the standard
library: no imaging package needed). The server keeps the newest frames of each run
(``labeling.keep_frames``) and the labeling page shows a request's frame with the frames before
it in its episode.

:func:`action_names` gives the names the page puts on its buttons and sliders, for the
``action_names`` of a run spec; :func:`observation_names` the names of the observation's
values it shows beside them, for ``observation_names``.
"""

from __future__ import annotations

import binascii
import struct
import zlib
from typing import Any

import numpy as np

from ._proto import rollouts_pb2

#: The largest frame the server accepts (``Step.frame``), in bytes.
MAX_FRAME_BYTES = 1 << 20

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", binascii.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(image: np.ndarray) -> bytes:
    """An ``H x W`` (grey), ``H x W x 3`` (RGB) or ``H x W x 4`` (RGBA) uint8 image as PNG bytes.

    Raises:
        ValueError: another shape or dtype.
    """
    pixels = np.asarray(image)
    if pixels.dtype != np.uint8:
        raise ValueError(f"frame: a uint8 image is needed, not {pixels.dtype}")
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.ndim != 3 or pixels.shape[2] not in (1, 3, 4) or pixels.shape[0] == 0 or pixels.shape[1] == 0:
        raise ValueError(f"frame: an H x W, H x W x 3 or H x W x 4 image is needed, not {pixels.shape}")
    height, width, channels = pixels.shape
    colour_type = {1: 0, 3: 2, 4: 6}[channels]
    rows = np.ascontiguousarray(pixels).reshape(height, width * channels)
    # Each row starts with its filter byte: 0, none.
    raw = np.concatenate([np.zeros((height, 1), dtype=np.uint8), rows], axis=1).tobytes()
    header = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return _PNG_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw, 6)) + _chunk(b"IEND", b"")


def render_frame(env: Any) -> rollouts_pb2.Frame:
    """The environment's ``render()`` (an rgb_array) as a ``Frame`` message.

    Raises:
        ValueError: the environment renders no array (make it with ``render_mode="rgb_array"``),
            or the PNG is over :data:`MAX_FRAME_BYTES`.
    """
    image = env.render()
    if image is None:
        raise ValueError('frames=True: env.render() returned None; make the environment with render_mode="rgb_array"')
    data = encode_png(np.asarray(image))
    if len(data) > MAX_FRAME_BYTES:
        raise ValueError(
            f"frame: the rendered image is {len(data)} bytes as PNG, more than the server's {MAX_FRAME_BYTES}; "
            "render smaller (e.g. a ResizeObservation-style wrapper around render)"
        )
    return rollouts_pb2.Frame(data=data, media_type="image/png")


# What the actions of gymnasium's own environments mean, from their documentation.
_KNOWN_ACTIONS: dict[str, list[str]] = {
    "CartPole": ["push left", "push right"],
    "MountainCar": ["accelerate left", "don't accelerate", "accelerate right"],
    "Acrobot": ["torque -1", "torque 0", "torque +1"],
    "LunarLander": ["do nothing", "fire left engine", "fire main engine", "fire right engine"],
    "FrozenLake": ["left", "down", "right", "up"],
    "CliffWalking": ["up", "right", "down", "left"],
    "Taxi": ["south", "north", "east", "west", "pickup", "drop off"],
    "Blackjack": ["stick", "hit"],
    "CarRacing": ["steer", "gas", "brake"],
    "Pendulum": ["torque"],
    "MountainCarContinuous": ["force"],
    "BipedalWalker": ["hip 1", "knee 1", "hip 2", "knee 2"],
}


def action_names(env: Any) -> list[str]:
    """The names of ``env``'s actions as a person labeling reads them, or ``[]`` when none
    are known: ``env.unwrapped.get_action_meanings()`` where the environment has it (Atari),
    else the documented meanings of gymnasium's own environments by id (``LunarLander-v3``:
    do nothing, fire left engine, ...). Continuous environments get one name per dimension."""
    unwrapped = getattr(env, "unwrapped", env)
    meanings = getattr(unwrapped, "get_action_meanings", None)
    if callable(meanings):
        try:
            return [str(m) for m in meanings()]
        except Exception:
            pass
    spec = getattr(env, "spec", None)
    env_id = getattr(spec, "id", "") or ""
    base = env_id.split("/")[-1].split("-v")[0]
    names = _KNOWN_ACTIONS.get(base, [])
    space = getattr(env, "action_space", None)
    n = getattr(space, "n", None)
    shape = getattr(space, "shape", None)
    if n is not None and len(names) == int(n):
        return list(names)
    if n is None and shape is not None and len(shape) == 1 and len(names) == int(shape[0]):
        return list(names)
    return []


_LANDER = ["x", "y", "x velocity", "y velocity", "angle", "angular velocity", "left leg contact", "right leg contact"]

#: The observation's values of gymnasium's own environments, as their documentation names them.
_KNOWN_OBSERVATIONS: dict[str, list[str]] = {
    "CartPole": ["cart position", "cart velocity", "pole angle", "pole angular velocity"],
    "Acrobot": ["cos θ1", "sin θ1", "cos θ2", "sin θ2", "θ1 velocity", "θ2 velocity"],
    "MountainCar": ["position", "velocity"],
    "MountainCarContinuous": ["position", "velocity"],
    "Pendulum": ["cos θ", "sin θ", "angular velocity"],
    "LunarLander": _LANDER,
    "LunarLanderContinuous": _LANDER,
}


def observation_names(env: Any) -> list[str]:
    """The names of ``env``'s observation values as a person labeling reads them, or ``[]``
    when none are known: the documented ones of gymnasium's own environments by id
    (``CartPole-v1``: cart position, cart velocity, pole angle, pole angular velocity), when
    their count matches the observation space."""
    spec = getattr(env, "spec", None)
    env_id = getattr(spec, "id", "") or ""
    base = env_id.split("/")[-1].split("-v")[0]
    names = _KNOWN_OBSERVATIONS.get(base, [])
    shape = getattr(getattr(env, "observation_space", None), "shape", None)
    if shape is not None and len(shape) == 1 and len(names) == int(shape[0]):
        return list(names)
    return []
