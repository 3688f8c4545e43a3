"""TLS against the real server: ``LocalServer(tls=True, client_ca=True)`` serves both APIs over
TLS with a CA the binary makes, and only clients presenting a certificate of that CA connect.
``Client`` and ``AsyncClient`` reach it with ``ca_file=``, ``client_cert=`` and ``client_key=``;
a client without a certificate, and a plaintext one, are refused."""

from __future__ import annotations

import asyncio
import ssl
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from apprentice_client import ApprenticeError, AsyncClient, Client, LocalServer
from conftest import ADMIN_TOKEN, TOKENS

RUN = {
    "name": "over-tls",
    "observation_dim": 4,
    "action_space": {"discrete": {"n": 2}},
    "algorithm": "dagger",
    "quota": {"episodes": 1},
    "iterations": 1,
}


@pytest.fixture(scope="module")
def tls_server(binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalServer]:
    srv = LocalServer(binary, tokens=TOKENS, data_dir=tmp_path_factory.mktemp("tls"), tls=True, client_ca=True)
    with srv:
        yield srv


def test_clients_with_the_ca_and_a_client_certificate_connect(tls_server: LocalServer) -> None:
    assert tls_server.grpc_url.startswith("https://")
    ca, cert, key = tls_server.ca_file, tls_server.client_cert, tls_server.client_key
    with Client(tls_server.grpc_url, token=ADMIN_TOKEN, ca_file=ca, client_cert=cert, client_key=key) as client:
        run = client.create_run(RUN)
        assert [r.id for r in client.list_runs()] == [run.id]

    async def read_back() -> str:
        client = AsyncClient(tls_server.grpc_address, token=ADMIN_TOKEN, ca_file=ca, client_cert=cert, client_key=key)
        try:
            return (await client.get_run(run.id)).id
        finally:
            await client.close()

    assert asyncio.run(read_back()) == run.id

    # The HTTP API over TLS, with the same files.
    context = ssl.create_default_context(cafile=str(tls_server.ca_file))
    context.load_cert_chain(str(tls_server.client_cert), str(tls_server.client_key))
    request = urllib.request.Request(
        f"{tls_server.http_url}/v1/runs/{run.id}", headers={"authorization": f"Bearer {ADMIN_TOKEN}"}
    )
    with urllib.request.urlopen(request, timeout=5, context=context) as response:
        assert response.status == 200


def test_a_client_without_a_certificate_or_without_tls_is_refused(tls_server: LocalServer) -> None:
    for client in (
        Client(tls_server.grpc_url, token=ADMIN_TOKEN, ca_file=tls_server.ca_file, timeout=5),
        Client(tls_server.grpc_address, token=ADMIN_TOKEN, timeout=5),
    ):
        with client, pytest.raises(ApprenticeError) as refused:
            client.list_runs()
        assert refused.value.code.name == "UNAVAILABLE", refused.value


def test_client_cert_and_key_go_together() -> None:
    with pytest.raises(ValueError, match="go together"):
        Client("https://127.0.0.1:1", client_cert="client.pem")
