"""The uvicorn the service runs under (``service.server.uvicorn_config``): httptools' HTTP/1.1 parser on asyncio's
own event loop (not uvloop, even where it is installed), checked on a live server's own connection and listening
socket rather than on the configuration alone."""

from __future__ import annotations

import socket

import httpx
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service_helpers import LiveServer


def test_a_live_server_parses_http_with_httptools_on_asyncios_loop(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:  # keep-alive: the connection stays open after the answer
        assert http.get("/healthz").status_code == 200
        protocols = list(server.server.server_state.connections)
        assert protocols and all(isinstance(p, HttpToolsProtocol) for p in protocols), protocols
        # the parser's own answer to a request it cannot read: 400 from httptools, the server carries on
        with socket.create_connection(("127.0.0.1", server.port), timeout=30) as raw:
            raw.sendall(b"POST /v1/sessions HTTP/1.1\r\nHost: x\r\nContent-Length: not a number\r\n\r\n")
            assert raw.recv(4096).startswith(b"HTTP/1.1 400 ")
        assert http.get("/healthz").status_code == 200
    listening = server.server.servers
    assert listening and all(type(s).__module__.startswith("asyncio") for s in listening), listening
