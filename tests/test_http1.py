"""The lean HTTP/1.1 connection (``shared_schemas.http1``) against scripted loopback servers.

Each server is a real socket on 127.0.0.1 that reads one request at a time and
answers with bytes written here by hand, so every framing the client must handle
(Content-Length, chunked, end of connection, interim 100, no body) and every way an
answer can be broken is sent exactly once, bounded by the test's own timeouts.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest

from shared_schemas.http1 import (
    MAX_HEAD_BYTES,
    ConnectionClosed,
    Http1Connection,
    ProtocolError,
)
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

TIMEOUT_S = 5.0
Answer = Callable[[bytes], bytes | None]
"""The raw request (head and body) → the bytes to send back; None closes at once."""


def _read_request(conn: socket.socket, pending: bytearray, head_only: bool) -> bytes | None:
    while b"\r\n\r\n" not in pending:
        data = conn.recv(65536)
        if not data:
            return None
        pending += data
    end = pending.index(b"\r\n\r\n") + 4
    head = bytes(pending[:end])
    if head_only:
        del pending[:end]
        return head
    length = 0
    for line in head.split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            length = int(line.split(b":", 1)[1])
    while len(pending) < end + length:
        data = conn.recv(65536)
        if not data:
            return None
        pending += data
    request = bytes(pending[: end + length])
    del pending[: end + length]
    return request


@contextmanager
def scripted(
    answers: list[Answer], head_only: bool = False
) -> Iterator[tuple[int, list[bytes], list[int]]]:
    """A one-connection-at-a-time server answering requests with ``answers`` in turn;
    it closes the connection after an answer with ``Connection: close`` or HTTP/1.0.
    ``head_only``: it reads a request's head only, answers, and closes with the body
    unread, as a server refusing a body over its limit does.

    Yields (port, the requests it read, the number of connections it accepted).
    """
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(TIMEOUT_S)
    seen: list[bytes] = []
    accepted = [0]
    todo = list(answers)

    def serve() -> None:
        while todo:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            accepted[0] += 1
            conn.settimeout(TIMEOUT_S)
            pending = bytearray()
            with conn:
                while todo:
                    request = _read_request(conn, pending, head_only)
                    if request is None:
                        break
                    seen.append(request)
                    reply = todo.pop(0)(request)
                    if reply is None:
                        break
                    conn.sendall(reply)
                    if head_only:
                        break
                    if b"connection: close" in reply.lower() or reply.startswith(b"HTTP/1.0"):
                        break  # as a server that closes after its answer

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1], seen, accepted
    finally:
        listener.close()
        thread.join(timeout=TIMEOUT_S)


def fixed(raw: bytes) -> Answer:
    return lambda _request: raw


def test_content_length_answers_reuse_one_connection() -> None:
    ok = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 2\r\n\r\n{}"
    with scripted([fixed(ok), fixed(ok)]) as (port, seen, accepted):
        conn = Http1Connection("127.0.0.1", port, TIMEOUT_S)
        first = conn.request("POST", "/a", b'{"x":1}', {"Content-Type": "application/json"})
        second = conn.request("GET", "/b")
        conn.close()
    assert (first.status, first.body, first.header("content-type")) == (
        200,
        b"{}",
        "application/json",
    )
    assert second.body == b"{}" and not second.will_close
    assert accepted[0] == 1  # kept alive
    assert seen[0].startswith(b"POST /a HTTP/1.1\r\nHost: 127.0.0.1:")
    assert b"\r\nContent-Length: 7\r\n\r\n" in seen[0] and seen[0].endswith(b'{"x":1}')
    assert b"Content-Length" not in seen[1]  # a GET without a body announces none


def test_chunked_answer_with_extensions_and_trailers() -> None:
    raw = (
        b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n"
        b"5;name=x\r\nhello\r\n6\r\n world\r\n0\r\nX-Trailer: 1\r\n\r\n"
    )
    with scripted([fixed(raw)]) as (port, _, _):
        response = Http1Connection("127.0.0.1", port, TIMEOUT_S).request("GET", "/")
    assert response.body == b"hello world"


def test_an_answer_framed_by_the_end_of_the_connection() -> None:
    with scripted([fixed(b"HTTP/1.0 200 OK\r\n\r\nuntil the end")]) as (port, _, _):
        response = Http1Connection("127.0.0.1", port, TIMEOUT_S).request("GET", "/")
    assert (response.body, response.will_close) == (b"until the end", True)


def test_interim_100_and_bodyless_answers() -> None:
    answers = [
        fixed(b"HTTP/1.1 100 Continue\r\n\r\nHTTP/1.1 201 Created\r\nContent-Length: 1\r\n\r\nx"),
        fixed(b"HTTP/1.1 204 No Content\r\n\r\n"),
        fixed(b"HTTP/1.1 200 OK\r\nContent-Length: 5\r\n\r\n"),  # to a HEAD: no body
    ]
    with scripted(answers) as (port, _, _):
        conn = Http1Connection("127.0.0.1", port, TIMEOUT_S)
        assert (conn.request("POST", "/").status, conn.request("POST", "/").status) == (201, 204)
        head = conn.request("HEAD", "/")
        conn.close()
    assert (head.status, head.body) == (200, b"")


def test_repeated_headers_are_joined_and_connection_close_is_seen() -> None:
    raw = b"HTTP/1.1 200 OK\r\nVary: a\r\nvary: b\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
    with scripted([fixed(raw)]) as (port, _, _):
        response = Http1Connection("127.0.0.1", port, TIMEOUT_S).request("GET", "/")
    assert response.header("Vary") == "a, b" and response.will_close


def test_a_large_body_arrives_whole() -> None:
    body = bytes(range(256)) * 4000  # 1 MB: sent in its own write, not copied
    echo: Answer = lambda request: (  # noqa: E731
        b"HTTP/1.1 200 OK\r\nX-Got: %d\r\nContent-Length: 0\r\n\r\n"
        % len(request.split(b"\r\n\r\n", 1)[1])
    )
    with scripted([echo]) as (port, seen, _):
        response = Http1Connection("127.0.0.1", port, TIMEOUT_S).request(
            "POST", "/frame", memoryview(body), {"Content-Type": "image/x-raw-rgb"}
        )
    assert response.header("x-got") == str(len(body)) and seen[0].endswith(body)


def test_an_answer_sent_before_the_body_was_read_is_returned() -> None:
    """The send breaks (the server closed with the body unread), yet its 413 came first:
    the caller gets the 413, not a broken pipe."""
    body = b'{"error":"too_large"}'
    reply = b"HTTP/1.1 413 Payload Too Large\r\nContent-Length: %d\r\n\r\n%s" % (len(body), body)
    with scripted([fixed(reply)], head_only=True) as (port, _, _):
        conn = Http1Connection("127.0.0.1", port, TIMEOUT_S)
        response = conn.request("POST", "/v1/detect", memoryview(bytes(8 << 20)), {})
        conn.close()
    assert (response.status, response.body) == (413, body)
    assert response.will_close  # the server has left: the next request needs a new socket


def test_a_send_broken_without_an_answer_raises_the_send_error() -> None:
    with scripted([lambda _request: None], head_only=True) as (port, _, _):
        conn = Http1Connection("127.0.0.1", port, TIMEOUT_S)
        with pytest.raises((BrokenPipeError, ConnectionResetError)):
            conn.request("POST", "/v1/detect", memoryview(bytes(8 << 20)), {})
        conn.close()


def test_a_closed_connection_before_any_answer_is_connection_closed() -> None:
    with scripted([lambda _request: None]) as (port, _, _):
        conn = Http1Connection("127.0.0.1", port, TIMEOUT_S)
        with pytest.raises(ConnectionClosed):
            conn.request("GET", "/")


@pytest.mark.parametrize(
    "raw",
    [
        b"SSH-2.0-OpenSSH\r\n\r\n",
        b"HTTP/1.1 200 OK\r\nno colon here\r\n\r\n",
        b"HTTP/1.1 200 OK\r\nContent-Length: nope\r\n\r\n",
        b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n",
        b"HTTP/1.1 200 OK\r\nX-Big: " + b"a" * (MAX_HEAD_BYTES + 10),
    ],
    ids=["not-http", "header-without-colon", "bad-length", "bad-chunk", "huge-head"],
)
def test_broken_answers_are_protocol_errors(raw: bytes) -> None:
    with scripted([fixed(raw)]) as (port, _, _):
        conn = Http1Connection("127.0.0.1", port, TIMEOUT_S)
        with pytest.raises(ProtocolError):
            conn.request("GET", "/")
        conn.close()


def test_a_body_cut_short_is_a_protocol_error() -> None:
    raw = b"HTTP/1.1 200 OK\r\nContent-Length: 10\r\nConnection: close\r\n\r\nabc"
    with (
        scripted([fixed(raw)]) as (port, _, _),
        pytest.raises(ProtocolError, match="3 of 10 body bytes"),
    ):
        Http1Connection("127.0.0.1", port, TIMEOUT_S).request("GET", "/")


def test_line_breaks_in_the_request_are_refused_before_sending() -> None:
    with scripted([fixed(b"HTTP/1.1 200 OK\r\nContent-Length: 0\r\n\r\n")]) as (port, seen, _):
        conn = Http1Connection("127.0.0.1", port, TIMEOUT_S)
        with pytest.raises(ValueError, match="line break"):
            conn.request("GET", "/", None, {"X-Id": "a\r\nInjected: 1"})
        with pytest.raises(ValueError, match="line break"):
            conn.request("GET", "/x HTTP/1.1\r\nHost: evil")
        assert conn.request("GET", "/").status == 200
        conn.close()
    assert len(seen) == 1


def test_a_timeout_is_an_oserror() -> None:
    listener = socket.create_server(("127.0.0.1", 0))  # accepts (backlog), never answers
    try:
        conn = Http1Connection("127.0.0.1", listener.getsockname()[1], 0.3)
        with pytest.raises(TimeoutError):
            conn.request("GET", "/")
        conn.close()
    finally:
        listener.close()


def test_against_the_real_sim_server() -> None:
    with LocalSimServer() as url, SimClient(url) as client:
        conn = client._connection()
        health = conn.request("GET", "/healthz")
        missing = conn.request("GET", "/v1/envs/nope")
        assert (health.status, missing.status) == (200, 404)
        assert health.header("content-type") == "application/json"
        assert len(health.header("x-request-id")) == 32
        assert client.health().status == "ok"  # the same connection, still usable
