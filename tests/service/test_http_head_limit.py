"""The request-head limit of the real server (uvicorn + httptools): oversized heads get 431 JSON before
parsing; bodies, however large and however the reads split them, are never counted as head."""
from __future__ import annotations

import json
import socket
import time

import pytest

from service.http_limits import MAX_HEAD_BYTES

from .browser import live_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(tmp_path_factory.mktemp("limits")) as (url, _env):
        host, port = url.rsplit("//", 1)[1].split(":")
        yield host, int(port)


def _exchange(addr, chunks: list[bytes], pause: float = 0.05) -> tuple[int, bytes]:
    with socket.create_connection(addr, timeout=30) as s:
        for c in chunks:
            s.sendall(c)
            time.sleep(pause)  # separate reads on the server side
        s.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split(b" ", 2)[1]), body


def _post(body_len: int, extra_headers: bytes = b"") -> bytes:
    return (b"POST /api/v1/cases/nope/submissions HTTP/1.1\r\nHost: t\r\nConnection: close\r\n"
            b"Content-Type: multipart/form-data; boundary=xyz\r\n" + extra_headers +
            b"Content-Length: " + str(body_len).encode() + b"\r\n\r\n")


@pytest.mark.parametrize("split", ["one_read", "head_end_split"])
def test_a_large_body_is_not_counted_as_head(server, split):
    body = b"x" * (3 * MAX_HEAD_BYTES)
    head = _post(len(body))
    chunks = [head + body] if split == "one_read" else [head[:-1], head[-1:] + body]
    status, payload = _exchange(server, chunks)
    assert status == 401 and json.loads(payload)["error"]["code"] == "unauthorized"  # reached the app


def test_an_oversized_head_gets_431_json(server):
    status, payload = _exchange(server, [_post(0, b"X-Big: " + b"a" * (2 * MAX_HEAD_BYTES) + b"\r\n")])
    assert status == 431 and json.loads(payload)["error"]["code"] == "header_too_large"
