"""Python exceptions for the server's gRPC statuses.

Every failed call raises an :class:`ApprenticeError` (or one of its subclasses, one per status
code a caller may want to catch) carrying the gRPC status code, the server's message and the
field the server names, if any (its messages read ``field: what is wrong``,
e.g. ``observations: has 3 values, not a multiple of observation_dim 4``).
"""

from __future__ import annotations

import grpc

__all__ = [
    "ApprenticeError",
    "InvalidArgument",
    "NotFound",
    "Unauthenticated",
    "PermissionDenied",
    "FailedPrecondition",
    "Conflict",
    "Unavailable",
    "from_rpc_error",
    "RETRYABLE_CODES",
]

#: Codes after which a call may be retried (the Rust worker's ``is_retryable``): the server
#: is restarting, the connection dropped, or the stream was cut.
RETRYABLE_CODES = frozenset(
    {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.UNKNOWN,
        grpc.StatusCode.CANCELLED,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.ABORTED,
        grpc.StatusCode.INTERNAL,
    }
)


class ApprenticeError(Exception):
    """A call to the apprentice server failed.

    Attributes:
        code: the gRPC status code (``grpc.StatusCode.INVALID_ARGUMENT``, ...).
        message: the server's message, e.g. ``observations: has 3 values, ...``.
        field: the field the message names, for ``INVALID_ARGUMENT`` (``"observations"``,
            ``"spec.quota"``, ``"steps[3].observation"``) and for ``NOT_FOUND`` where the
            server names one (``"version"``, ``"run_id"``); ``None`` otherwise.
        method: the RPC that failed, e.g. ``"Policies.Act"``.
    """

    def __init__(
        self,
        code: grpc.StatusCode,
        message: str,
        method: str = "",
        field: str | None = None,
    ) -> None:
        self.code = code
        self.message = message
        self.method = method
        self.field = field
        where = f"{method}: " if method else ""
        super().__init__(f"{where}{code.name}: {message}")

    @property
    def retryable(self) -> bool:
        """Whether the failure is one a retry may cure (see :data:`RETRYABLE_CODES`)."""
        return self.code in RETRYABLE_CODES


class InvalidArgument(ApprenticeError):
    """The request was refused: :attr:`field` names what is wrong (``INVALID_ARGUMENT``)."""


class NotFound(ApprenticeError):
    """An unknown run, session, version or dataset (``NOT_FOUND``)."""


class Unauthenticated(ApprenticeError):
    """No token, or one the server does not know (``UNAUTHENTICATED``)."""


class PermissionDenied(ApprenticeError):
    """The token's role may not make this call, e.g. a worker creating a run
    (``PERMISSION_DENIED``)."""


class FailedPrecondition(ApprenticeError):
    """The run is not in a state that allows the call (``FAILED_PRECONDITION``)."""


class Conflict(ApprenticeError):
    """A conflicting write: a dataset name already taken, a run name held by another spec
    under ``if_absent`` (``ALREADY_EXISTS``), or someone else's lease (``ABORTED``)."""


class Unavailable(ApprenticeError):
    """The server cannot be reached or is shutting down (``UNAVAILABLE``)."""


_BY_CODE = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
    grpc.StatusCode.ABORTED: Conflict,
    grpc.StatusCode.ALREADY_EXISTS: Conflict,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
}


def _field_of(message: str) -> str | None:
    """The field at the front of a message of the form ``field: what is wrong``."""
    head, sep, _ = message.partition(": ")
    if sep and head and " " not in head:
        return head
    return None


def from_rpc_error(error: grpc.RpcError, method: str = "") -> ApprenticeError:
    """Turns a ``grpc.RpcError`` into the matching :class:`ApprenticeError` subclass."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    message = error.details() if hasattr(error, "details") else str(error)
    message = message or ""
    cls = _BY_CODE.get(code, ApprenticeError)
    field = _field_of(message)
    return cls(code, message, method=method, field=field)
