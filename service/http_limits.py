"""Request limits before any route runs: header count and size (431), body size (413).

Two layers, since neither alone is enough:
- :class:`LimitedHttpToolsProtocol` (``physreg serve`` runs uvicorn with it) counts the bytes of a
  request head while they arrive and answers 431 once they pass :data:`MAX_HEAD_BYTES`: a 128 MB
  header is cut off after about one socket read, before it is parsed, buffered or decoded.
- :class:`RequestLimits` (ASGI, outermost) checks what reaches the app under any server: the
  number of headers, each header's size and their total, a declared Content-Length, and the bytes
  a body actually streams (routes other than the upload take at most :data:`MAX_BODY_BYTES`; the
  upload route applies its own, per-case limit while it streams).
Every refusal is the JSON error shape.
"""
from __future__ import annotations

import json
import logging
from functools import lru_cache

log = logging.getLogger(__name__)

MAX_HEADERS = 64
MAX_HEADER_BYTES = 8 * 1024          # one header, name plus value
MAX_HEAD_BYTES = 32 * 1024           # request line plus all headers
MAX_BODY_BYTES = 1024 * 1024         # JSON bodies of every route but the upload
UPLOAD_SUFFIX = "/submissions"


def _json(status: int, code: str, message: str, hint: str = "") -> tuple[int, bytes]:
    return status, json.dumps({"error": {"code": code, "message": message, "hint": hint}}).encode()


def head_error(headers) -> tuple[int, bytes] | None:
    """(status, JSON body) when the ASGI ``headers`` break a limit, else None."""
    if len(headers) > MAX_HEADERS:
        return _json(431, "header_too_large", f"{len(headers)} request headers, at most {MAX_HEADERS} are accepted")
    total = 0
    for name, value in headers:
        n = len(name) + len(value)
        if n > MAX_HEADER_BYTES:
            return _json(431, "header_too_large", f"header {name[:64].decode('latin-1')!r} is {n} bytes, at most "
                         f"{MAX_HEADER_BYTES} are accepted")
        total += n
    if total > MAX_HEAD_BYTES:
        return _json(431, "header_too_large", f"request headers total {total} bytes, at most {MAX_HEAD_BYTES}")
    return None


def _content_length(headers) -> int | None | str:
    for name, value in headers:
        if name == b"content-length":
            return int(value) if value.isdigit() else "bad"
    return None


class RequestLimits:
    """ASGI middleware enforcing the limits above on every HTTP request."""

    def __init__(self, app, max_body_bytes: int = MAX_BODY_BYTES):
        self.app, self.max_body = app, max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = scope["headers"]
        err = head_error(headers)
        length = _content_length(headers)
        if err is None and length == "bad":
            err = _json(400, "bad_request", "Content-Length is not a number")
        upload = scope["method"] == "POST" and scope["path"].endswith(UPLOAD_SUFFIX)
        if err is None and not upload and isinstance(length, int) and length > self.max_body:
            err = _json(413, "too_large", f"request body of {length} bytes, at most {self.max_body} are accepted")
        if err is not None:
            return await _send_json(send, *err)
        if upload:
            return await self.app(scope, receive, send)
        return await self.app(scope, _counting(receive, self.max_body), send)


def _counting(receive, limit: int):
    seen = 0

    async def wrapped():
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                from .api.deps import ApiError

                raise ApiError(413, "too_large", f"request body over {limit} bytes", "")
        return message
    return wrapped


async def _send_json(send, status: int, body: bytes) -> None:
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


@lru_cache(maxsize=1)
def _protocol_class():
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class LimitedHttpToolsProtocol(HttpToolsProtocol):
        """uvicorn's httptools protocol that stops reading a request head past MAX_HEAD_BYTES (431 JSON)."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._in_head, self._head_bytes, self._tail = True, 0, b""

        def on_message_complete(self) -> None:
            # The next request on this connection starts a new head. (Not in on_message_begin: the
            # parser calls it while parsing the very chunk that data_received has just counted.)
            """Reset the head counter for the next request on the connection."""
            super().on_message_complete()
            self._in_head, self._head_bytes, self._tail = True, 0, b""

        def on_headers_complete(self) -> None:
            """Stop counting head bytes: the body follows."""
            self._in_head = False
            super().on_headers_complete()

        def data_received(self, data: bytes) -> None:
            """Count head bytes and reject an oversized request head before parsing it."""
            if self._in_head:
                # Count the head only: the chunk that ends it ("\r\n\r\n", possibly split across two
                # reads) usually carries the start of the body too, which is the upload's business.
                buf = self._tail + data
                end = buf.find(b"\r\n\r\n")
                self._head_bytes += len(data) if end < 0 else max(0, end + 4 - len(self._tail))
                self._tail = buf[-3:]
                if self._head_bytes > MAX_HEAD_BYTES + MAX_HEADER_BYTES:
                    self._reject()
                    return
            super().data_received(data)

        def _reject(self) -> None:
            status, body = _json(431, "header_too_large", f"request head over {MAX_HEAD_BYTES} bytes")
            self.transport.write(b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: application/json\r\n"
                                 b"content-length: " + str(len(body)).encode() + b"\r\nconnection: close\r\n\r\n" + body)
            self.transport.close()
            self._in_head = False

    return LimitedHttpToolsProtocol


def __getattr__(name):  # uvicorn is imported only when the server class is asked for
    if name == "LimitedHttpToolsProtocol":
        return _protocol_class()
    raise AttributeError(name)
