"""Start a local apprentice server process (for tests, notebooks and examples).

::

    with LocalServer("target/debug/apprentice", tokens={"admin": "AAA", "worker": "WWW"}) as server:
        client = Client(server.grpc_address, token="AAA")

The server gets a fresh data folder (a temporary one unless ``data_dir`` is given), free
loopback ports for gRPC and HTTP, and the tokens in ``APPRENTICE_TOKENS``; :meth:`start` waits
until ``/healthz`` answers and the gRPC port accepts connections, :meth:`stop` sends SIGTERM
(the server drains and exits 0) and kills it if it does not exit in time.

With ``tls=True`` it serves both APIs over TLS, with a CA and certificates the binary makes
(``apprentice tls self-signed``) in ``data_dir/tls``; clients trust ``server.ca_file``::

    with LocalServer(binary, tokens=TOKENS, tls=True) as server:
        client = Client(server.grpc_url, token="AAA", ca_file=server.ca_file)

``client_ca=True`` also asks every client for a certificate of that CA (``server.client_cert``
and ``server.client_key``).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import ssl
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Mapping
from pathlib import Path

__all__ = ["LocalServer", "free_port"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class LocalServer:
    """An ``apprentice serve`` child process on loopback ports.

    Args:
        binary: the ``apprentice`` executable.
        tokens: role -> token (roles ``admin``, ``worker``, ``labeler``); ``None`` starts an
            open server.
        data_dir: the SQLite folder; a temporary one (removed by :meth:`stop`) when ``None``.
        log_path: where the server's stdout and stderr go (``data_dir/server.log`` by default).
        startup_timeout: seconds to wait for the server to answer.
        tls: serve over TLS with a certificate of a CA made for it (``ca_file``).
        client_ca: with ``tls``, accept only clients presenting a certificate of that CA
            (``client_cert``, ``client_key``).
    """

    def __init__(
        self,
        binary: str | Path,
        tokens: Mapping[str, str] | None = None,
        data_dir: str | Path | None = None,
        log_path: str | Path | None = None,
        startup_timeout: float = 30.0,
        tls: bool = False,
        client_ca: bool = False,
    ) -> None:
        if client_ca and not tls:
            raise ValueError("client_ca=True needs tls=True")
        self.binary = Path(binary)
        if not self.binary.is_file():
            raise FileNotFoundError(
                f"no apprentice binary at {self.binary}; build it (cargo build) or point APPRENTICE_BIN at one"
            )
        self.tokens = dict(tokens or {})
        self._own_dir = data_dir is None
        self.data_dir = Path(data_dir) if data_dir is not None else Path(tempfile.mkdtemp(prefix="apprentice-"))
        self.log_path = Path(log_path) if log_path else self.data_dir / "server.log"
        self.startup_timeout = startup_timeout
        self.grpc_port = free_port()
        self.http_port = free_port()
        self.process: subprocess.Popen[bytes] | None = None
        self.tls = tls
        self.client_ca = client_ca
        tls_dir = self.data_dir / "tls"
        #: The CA the server's certificate is issued by (``None`` without TLS).
        self.ca_file: Path | None = tls_dir / "ca.pem" if tls else None
        #: A client certificate of that CA and its key, for ``client_ca=True``.
        self.client_cert: Path | None = tls_dir / "client.pem" if tls else None
        self.client_key: Path | None = tls_dir / "client-key.pem" if tls else None

    @property
    def grpc_address(self) -> str:
        """``127.0.0.1:PORT`` of the gRPC API."""
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def grpc_url(self) -> str:
        """``http://127.0.0.1:PORT`` of the gRPC API, ``https://`` with TLS."""
        return f"{'https' if self.tls else 'http'}://{self.grpc_address}"

    @property
    def http_url(self) -> str:
        """``http://127.0.0.1:PORT`` of the HTTP API, ``https://`` with TLS."""
        return f"{'https' if self.tls else 'http'}://127.0.0.1:{self.http_port}"

    def _tls_flags(self) -> list[str]:
        """Makes the TLS files (once) and returns serve's flags for them."""
        if not self.tls:
            return []
        tls_dir = self.data_dir / "tls"
        if not (tls_dir / "cert.pem").is_file():
            hosts = ["--host", "127.0.0.1", "--host", "localhost"]
            subprocess.run(
                [str(self.binary), "tls", "self-signed", "--out", str(tls_dir), *hosts, "--client"],
                check=True,
                capture_output=True,
            )
        flags = ["--tls-cert", str(tls_dir / "cert.pem"), "--tls-key", str(tls_dir / "key.pem")]
        if self.client_ca:
            flags += ["--tls-client-ca", str(tls_dir / "ca.pem")]
        return flags

    def start(self) -> LocalServer:
        """Starts the process and waits until it serves (raises ``RuntimeError`` with the end
        of its log when it does not)."""
        env = dict(os.environ)
        env.pop("APPRENTICE_CONFIG", None)
        if self.tokens:
            env["APPRENTICE_TOKENS"] = ",".join(f"{role}:{token}" for role, token in self.tokens.items())
        else:
            env.pop("APPRENTICE_TOKENS", None)
        env.setdefault("RUST_LOG", "warn")
        # Errors without anyhow's backtrace, so the first lines of the log say what went wrong.
        env.setdefault("RUST_LIB_BACKTRACE", "0")
        self.data_dir.mkdir(parents=True, exist_ok=True)
        tls_flags = self._tls_flags()
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen(
                [
                    str(self.binary),
                    "serve",
                    "--data-dir",
                    str(self.data_dir),
                    "--grpc-addr",
                    self.grpc_address,
                    "--http-addr",
                    f"127.0.0.1:{self.http_port}",
                    *tls_flags,
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                message = f"the server exited with {self.process.returncode}:\n{self.log_tail()}"
                self.stop()
                raise RuntimeError(message)
            if self._healthy():
                return self
            time.sleep(0.05)
        message = f"the server did not answer within {self.startup_timeout} s:\n{self.log_tail()}"
        self.kill()
        self.stop()
        raise RuntimeError(message)

    def _healthy(self) -> bool:
        context = None
        if self.tls:
            context = ssl.create_default_context(cafile=str(self.ca_file))
            if self.client_ca:
                context.load_cert_chain(str(self.client_cert), str(self.client_key))
        try:
            # /readyz, not /healthz: the ports answer while the server starts (the runs loaded,
            # the schema migrated), and gRPC calls made then find no service yet.
            with urllib.request.urlopen(f"{self.http_url}/readyz", timeout=1, context=context) as response:
                if response.status != 200:
                    return False
        except (urllib.error.URLError, ConnectionError, OSError):
            return False
        try:
            with socket.create_connection(("127.0.0.1", self.grpc_port), timeout=1):
                return True
        except OSError:
            return False

    def log_tail(self, lines: int = 40) -> str:
        """The last lines of the server's log."""
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return "(no log)"

    def stop(self, timeout: float = 20.0, remove_data: bool | None = None) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout`` s; returns the exit code. Removes a
        temporary data folder (or ``data_dir`` when ``remove_data`` is true)."""
        code = None
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                code = self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        elif self.process is not None:
            code = self.process.returncode
        self.process = None
        if remove_data if remove_data is not None else self._own_dir:
            shutil.rmtree(self.data_dir, ignore_errors=True)
        return code

    def kill(self) -> None:
        """SIGKILL, for crash tests; the data folder stays."""
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()

    def restart(self) -> LocalServer:
        """Stops the server (keeping its data) and starts it again on the same ports."""
        self.stop(remove_data=False)
        return self.start()

    def __enter__(self) -> LocalServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
