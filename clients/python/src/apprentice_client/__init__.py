"""Python client for apprentice: interactive imitation learning (DAgger) as a service.

- :class:`Client`: runs, policies, remote ``Act``, datasets, the GUITAR reward and resets;
  :class:`AsyncClient` (``apprentice_client.aio``) is the same over ``grpc.aio``.
- :class:`Worker`: rolls out a run's beta-mixture in any gymnasium environment with your
  expert, streams the labeled steps, follows the policy versions until the run completes;
  :class:`VectorWorker` does it over a gymnasium vector environment.
- :func:`compare`: runs several specs (BC against DAgger) on one simulator and expert with
  the same label budget and returns their curves side by side.
- :class:`LocalPolicy`: evaluates a published policy version with numpy.
- :class:`LocalServer`: starts an ``apprentice serve`` process on loopback ports.
"""

from ._proto import types_pb2 as types
from .aio import AsyncClient
from .client import Client, EvaluationEpisode, PolicyUpdate, Transition
from .compare import Comparison, Curve, CurvePoint, compare
from .errors import (
    ApprenticeError,
    Conflict,
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    Unauthenticated,
    Unavailable,
)
from .frames import action_names, encode_png, observation_names
from .policy import ActionSpace, BetaPart, LocalPolicy
from .server import LocalServer
from .spec import run_spec
from .vector import VectorWorker
from .worker import EpisodeRecord, EvaluationRecord, Gate, Worker, WorkerStats

__version__ = "0.1.0"

__all__ = [
    "Client",
    "AsyncClient",
    "Worker",
    "VectorWorker",
    "WorkerStats",
    "EpisodeRecord",
    "Gate",
    "BetaPart",
    "LocalPolicy",
    "ActionSpace",
    "LocalServer",
    "PolicyUpdate",
    "Transition",
    "EvaluationEpisode",
    "EvaluationRecord",
    "run_spec",
    "compare",
    "Comparison",
    "Curve",
    "CurvePoint",
    "action_names",
    "observation_names",
    "encode_png",
    "types",
    "ApprenticeError",
    "InvalidArgument",
    "NotFound",
    "Unauthenticated",
    "PermissionDenied",
    "FailedPrecondition",
    "Conflict",
    "Unavailable",
]
