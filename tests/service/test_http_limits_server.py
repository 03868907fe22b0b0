"""Request-head limits on a real uvicorn (httptools) on a loopback port, as ``physreg serve`` runs it:
an oversized head is answered 431 JSON after about one socket read, and the server stays healthy."""
import json
import socket
import threading
import time

import pytest

from service.http_limits import MAX_HEAD_BYTES, LimitedHttpToolsProtocol


@pytest.fixture
def server(settings):
    import uvicorn

    from service.app import create_app

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(create_app(settings), fd=sock.fileno(), http=LimitedHttpToolsProtocol,
                            log_level="warning", lifespan="on")
    srv = uvicorn.Server(config)
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    t_end = time.monotonic() + 20
    while not srv.started:
        assert time.monotonic() < t_end, "uvicorn did not start"
        time.sleep(0.02)
    yield port
    srv.should_exit = True
    t.join(10)
    sock.close()


def _response(s: socket.socket, timeout=10.0) -> bytes:
    s.settimeout(timeout)
    out = b""
    try:
        while chunk := s.recv(65536):
            out += chunk
    except (ConnectionResetError, socket.timeout):
        pass
    return out


def _get(port, path="/healthz") -> tuple[int, bytes]:
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
        raw = _response(s)
    return int(raw.split(b" ", 2)[1]), raw.partition(b"\r\n\r\n")[2]


@pytest.mark.parametrize("total_mb", [1, 128])
def test_huge_header_is_cut_off_with_431_json(server, total_mb):
    with socket.create_connection(("127.0.0.1", server)) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
        sent, block, t0 = 0, b"a" * 65536, time.monotonic()
        try:
            while sent < total_mb << 20:
                s.sendall(block)
                sent += len(block)
        except (BrokenPipeError, ConnectionResetError):
            pass
        raw = _response(s)
        elapsed = time.monotonic() - t0
    head, _, body = raw.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 431"), raw[:200]
    assert json.loads(body)["error"]["code"] == "header_too_large"
    if total_mb == 128:  # the server stopped reading long before 128 MB arrived
        assert sent < 64 << 20 and elapsed < 10, (sent, elapsed)
    assert _get(server) [0] == 200


def test_header_count_and_normal_requests_on_the_real_server(server):
    assert _get(server)[0] == 200
    with socket.create_connection(("127.0.0.1", server)) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + b"".join(b"X-%d: 1\r\n" % i for i in range(200))
                  + b"Connection: close\r\n\r\n")
        raw = _response(s)
    assert raw.startswith(b"HTTP/1.1 431") and json.loads(raw.partition(b"\r\n\r\n")[2])["error"]["code"] == \
        "header_too_large"
    assert len(b"X-1: 1\r\n") * 200 < MAX_HEAD_BYTES  # refused by count, not by size


@pytest.mark.parametrize("split", [None, 7, 3])
def test_head_and_body_in_one_write_count_only_the_head(server, split):
    """A client writes the head and megabytes of body at once (or the blank line split over writes):
    only the head counts toward the limit; the route answers (401 here: no token), not 431."""
    body = b"--B\r\nContent-Disposition: form-data; name=\"field\"; filename=\"f.npy\"\r\n\r\n" + b"\0" * (2 << 20)
    head = (b"POST /api/v1/cases/x/submissions HTTP/1.1\r\nHost: x\r\nConnection: close\r\n"
            b"Content-Type: multipart/form-data; boundary=B\r\nContent-Length: %d\r\n\r\n" % len(body))
    data = head + body
    with socket.create_connection(("127.0.0.1", server)) as s:
        if split is None:
            s.sendall(data)
        else:  # the CRLFCRLF cut in the middle, in two writes with a pause
            cut = len(head) - split
            s.sendall(data[:cut])
            time.sleep(0.2)
            s.sendall(data[cut:])
        raw = _response(s)
    assert raw.startswith(b"HTTP/1.1 401"), raw[:300]
