"""A live worker's control stream (``Rollouts.Live``), as :class:`~apprentice_client.Worker`
uses it with ``live=True``: people watch the worker on the ``/live`` console, take it over
when the learner errs and drive it; the steps they drive are stored with their actions as
labels (HG-DAgger with a person for its gate).

The stream runs on a thread of its own and is opened again when it drops. At every step the
worker asks :meth:`LiveLink.decide` who acts, as the Rust worker does (``src/worker/live.rs``):

- held by a person: the person's newest action executes and labels the step; a late action
  (none for ``late_after_ms``) is held (executed again) or pauses the worker, as the run's
  ``live.late_action`` says; before the person's first action the learner's proposal
  executes under hold, unlabeled;
- not held: the learner acts (the step is stored unaggregated), unless its uncertainty is above
  ``live.help_uncertainty``: then the worker asks for help and pauses until a person takes it
  over or ``help_timeout_seconds`` pass (then the learner drives, and asks again only once it
  has been sure);
- cut off from the server: the learner acts, or the worker pauses, as ``live.control_lost``
  says.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from ._proto import rollouts_pb2
from ._proto import types_pb2 as pb
from .client import Client

__all__ = ["LiveLink", "Person", "uncertainty"]


@dataclass
class Person:
    """The person holding the worker acts at this step."""

    segment: int
    action: Any
    #: Control passed to the person at this step.
    takeover: bool


#: Nobody steps now (paused); ``help`` when the worker asks for help.
WAIT = "wait"
HELP = "help"
LEARNER = "learner"


def uncertainty(policy: Any, observation: np.ndarray, t: int = 0) -> float:
    """How unsure the learner is, in [0, 1]: 1 - (p1 - p2), the margin between its two likeliest
    actions, for discrete policies (the most over a multi-discrete space's components); an
    ensemble's disagreement, at most 1, otherwise."""
    space = policy.action_space
    if not space.is_categorical:
        return float(min(1.0, max(0.0, policy.disagreement(observation))))
    p = np.asarray(policy.probabilities(np.asarray(observation, dtype=np.float32).reshape(1, -1), t=t))[0]
    most, start = 0.0, 0
    for n in space.blocks:
        block = np.sort(p[start : start + n])[::-1]
        start += n
        second = block[1] if len(block) > 1 else 0.0
        most = max(most, 1.0 - float(block[0] - second))
    return float(min(1.0, max(0.0, most)))


class LiveLink:
    """The control stream of one live worker's session, kept open on a thread."""

    def __init__(self, client: Client, session_id: str, worker: str, to_action: Any) -> None:
        self._client = client
        self._session_id = session_id
        self._worker = worker
        self._to_action = to_action
        self._lock = threading.Lock()
        self._connected = False
        self._segment: tuple[int, bool] | None = None
        self._newest: tuple[int, Any, float] | None = None
        self._executed = (0, 0)
        self._frames: queue.Queue[rollouts_pb2.LiveUpdate | None] = queue.Queue(maxsize=2)
        self._settings: rollouts_pb2.LiveSettings | None = None
        self._opened = threading.Event()
        self._closed = threading.Event()
        self._help_since: float | None = None
        self._help_expired = False
        self._call: Any = None
        self._thread = threading.Thread(target=self._keep_open, name=f"live-{worker}", daemon=True)
        self._thread.start()
        if not self._opened.wait(30):
            self.close()
            raise RuntimeError("the live control stream did not open in 30 s")

    @property
    def settings(self) -> rollouts_pb2.LiveSettings:
        assert self._settings is not None
        return self._settings

    @property
    def period(self) -> float:
        """Seconds between steps: 1 / frames_per_second."""
        return 1.0 / max(1, self.settings.frames_per_second)

    @property
    def holder_segment(self) -> int:
        """The segment a person holds now (0: nobody)."""
        with self._lock:
            return self._segment[0] if self._segment else 0

    def close(self) -> None:
        self._closed.set()
        if self._call is not None:
            self._call.cancel()
        with contextlib.suppress(queue.Full):
            self._frames.put_nowait(None)

    def decide(self, uncertainty: float) -> Person | str:
        """Who acts at this step: a :class:`Person`, ``"learner"``, ``"wait"`` or ``"help"``."""
        s = self.settings
        with self._lock:
            if not self._connected:
                return WAIT if s.control_lost == pb.CONTROL_LOST_PAUSE else LEARNER
            if self._segment is not None:
                self._help_since = None
                segment, started = self._segment
                if self._newest is None:
                    return WAIT if s.late_action == pb.LATE_ACTION_PAUSE else LEARNER
                sequence, action, at = self._newest
                if s.late_action == pb.LATE_ACTION_PAUSE and time.monotonic() - at > s.late_after_ms / 1000:
                    return WAIT
                self._segment = (segment, True)
                # When the action first executed: a held action executes again at every step.
                if self._executed[0] != sequence:
                    self._executed = (sequence, time.time_ns() // 1000)
                return Person(segment, action, not started)
        if not s.HasField("help_uncertainty") or uncertainty <= s.help_uncertainty:
            self._help_since, self._help_expired = None, False
            return LEARNER
        if self._help_expired:
            return LEARNER
        if self._help_since is None:
            self._help_since = time.monotonic()
        if time.monotonic() - self._help_since > s.help_timeout_seconds:
            self._help_since, self._help_expired = None, True
            return LEARNER
        return HELP

    def send_frame(self, frame: rollouts_pb2.LiveFrame) -> None:
        """Sends the worker's newest state (an older one still waiting is replaced)."""
        with self._lock:
            frame.executed_sequence, frame.executed_at_us = self._executed
        frame.captured_at_ms = time.time_ns() // 1_000_000
        update = rollouts_pb2.LiveUpdate(frame=frame)
        while True:
            try:
                self._frames.put_nowait(update)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._frames.get_nowait()

    def _outgoing(self) -> Iterator[rollouts_pb2.LiveUpdate]:
        yield rollouts_pb2.LiveUpdate(hello=rollouts_pb2.LiveHello(session_id=self._session_id, worker=self._worker))
        while not self._closed.is_set():
            update = self._frames.get()
            if update is None:
                return
            yield update

    def _keep_open(self) -> None:
        delay = 0.1
        while not self._closed.is_set():
            try:
                self._call = self._client.rollouts.Live(self._outgoing(), metadata=self._client._call_metadata)
                for message in self._call:
                    self._handle(message)
                delay = 0.1
            except grpc.RpcError:
                pass
            with self._lock:
                self._connected, self._segment, self._newest = False, None, None
            if self._closed.wait(delay):
                return
            delay = min(2.0, delay * 2)

    def _handle(self, message: rollouts_pb2.LiveControl) -> None:
        kind = message.WhichOneof("control")
        with self._lock:
            if kind == "settings":
                self._settings = message.settings
                self._connected = True
                self._opened.set()
            elif kind == "taken_over":
                self._segment, self._newest = (message.taken_over.segment, False), None
                self._executed = (0, 0)
            elif kind == "action":
                act = message.action
                held = self._segment[0] if self._segment else 0
                if held == act.segment and (self._newest is None or act.sequence > self._newest[0]):
                    self._newest = (act.sequence, self._to_action(act.action), time.monotonic())
            elif kind == "released" and self._segment and self._segment[0] == message.released.segment:
                self._segment, self._newest = None, None
