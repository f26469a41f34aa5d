"""A minimal HTTP/1.1 client connection: one socket, one request at a time, kept alive.

Why not ``http.client``: on the 2-core development machine it costs ~150-200 µs a
request over a raw socket (``bench/hot_path.py``'s ``client_floor``): it builds a new
buffered file object and an ``email`` header parser for every response. A training
step is one small request on a kept-alive loopback connection, so that is a sixth of
its overhead. This module does only what the project's two clients need: send a
request in one write, read the status line, the headers and a body framed by
``Content-Length``, chunked transfer coding or the end of the connection.

Errors are the socket's own (``OSError``: refused, reset, timed out), plus
``ConnectionClosed`` (a ``ConnectionResetError``) when a kept-alive socket turns out
to have been closed before any answer came, and ``ProtocolError`` (an ``OSError``)
for an answer that is not HTTP/1.x. ``shared_schemas.transport`` decides what to
retry from those types. A send broken because the server stopped reading the body is
not an error when the server answered first (a 413 for a body over its limit): that
answer is returned, marked ``will_close``.
"""

from __future__ import annotations

import socket
import ssl
from dataclasses import dataclass, replace

MAX_HEAD_BYTES = 64 * 1024
"""Status line and headers of one answer; more is refused as a broken server."""
RECV_BYTES = 256 * 1024
JOIN_BODY_BELOW = 64 * 1024
"""Bodies smaller than this go out in the same write as the headers (one segment)."""
BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})
"""Methods that announce ``Content-Length: 0`` when they carry no body."""


class ConnectionClosed(ConnectionResetError):
    """The server closed the connection before sending any of the answer."""


class ProtocolError(OSError):
    """An answer that does not parse as HTTP/1.x (or is larger than allowed)."""


@dataclass(frozen=True, slots=True)
class Http1Response:
    status: int
    headers: dict[str, str]
    """Lower-case names; repeated headers joined with ``", "``."""
    body: bytes
    will_close: bool
    """The server will close the connection after this answer: open a new one."""

    def header(self, name: str, default: str = "") -> str:
        return self.headers.get(name.lower(), default)


class Http1Connection:
    """``request(method, path, body, headers)`` over one socket, opened on first use."""

    def __init__(
        self, host: str, port: int, timeout_s: float, tls: ssl.SSLContext | None = None
    ) -> None:
        self.host = host
        self.port = port
        self.timeout_s = timeout_s
        self.tls = tls
        default_port = 443 if tls is not None else 80
        name = f"[{host}]" if ":" in host else host
        self.host_header = name if port == default_port else f"{name}:{port}"
        self.sock: socket.socket | None = None
        self._buffer = bytearray()

    def connect(self) -> None:
        sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.tls is not None:
            sock = self.tls.wrap_socket(sock, server_hostname=self.host)
        self.sock = sock
        self._buffer.clear()

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self._buffer.clear()

    def request(
        self,
        method: str,
        path: str,
        body: bytes | memoryview | None = None,
        headers: dict[str, str] | None = None,
    ) -> Http1Response:
        if self.sock is None:
            self.connect()
        assert self.sock is not None
        try:
            self._send(self.sock, method, path, body, headers or {})
        except (BrokenPipeError, ConnectionResetError):
            # The server stopped reading in the middle of the body: it may have answered
            # first (a 413 for a body over its limit goes out before the body is read),
            # and that answer says more than the broken send. Without one, the send's
            # error stands.
            early = self._early_answer(self.sock, method)
            if early is None:
                raise
            return early
        return self._read_response(self.sock, method)

    def _early_answer(self, sock: socket.socket, method: str) -> Http1Response | None:
        """The answer a server sent before it stopped reading, if it can still be read."""
        try:
            response = self._read_response(sock, method)
        except OSError:
            return None
        return replace(response, will_close=True)  # the server has left the connection

    # ---- sending ----------------------------------------------------------------------

    def _send(
        self,
        sock: socket.socket,
        method: str,
        path: str,
        body: bytes | memoryview | None,
        headers: dict[str, str],
    ) -> None:
        lines = [f"{method} {path} HTTP/1.1", f"Host: {self.host_header}"]
        lines += [f"{name}: {value}" for name, value in headers.items()]
        if body is not None:
            lines.append(f"Content-Length: {memoryview(body).nbytes}")
        elif method in BODY_METHODS:
            lines.append("Content-Length: 0")
        for line in lines:
            if "\r" in line or "\n" in line:  # would smuggle a header or a request in
                raise ValueError(f"a line break inside the request line or a header: {line!r}")
        head = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")
        if body is None:
            sock.sendall(head)
        elif memoryview(body).nbytes < JOIN_BODY_BELOW:
            sock.sendall(head + bytes(body))
        else:  # no copy of a large body (a frame): two writes, TCP_NODELAY keeps them prompt
            sock.sendall(head)
            sock.sendall(body)

    # ---- reading ----------------------------------------------------------------------

    def _fill(self, sock: socket.socket) -> bool:
        """Read what is there into the buffer; False at the end of the stream."""
        data = sock.recv(RECV_BYTES)
        if not data:
            return False
        self._buffer += data
        return True

    def _read_until(self, sock: socket.socket, delimiter: bytes, what: str) -> bytes:
        """The buffered bytes up to ``delimiter`` (consumed, not returned), reading more."""
        while True:
            end = self._buffer.find(delimiter)
            if end >= 0:
                data = bytes(self._buffer[:end])
                del self._buffer[: end + len(delimiter)]
                return data
            if len(self._buffer) > MAX_HEAD_BYTES:
                raise ProtocolError(f"{what} is over {MAX_HEAD_BYTES} bytes")
            if not self._fill(sock):
                raise ProtocolError(f"the connection closed in the middle of {what}")

    def _read_head(self, sock: socket.socket) -> bytes:
        if not self._buffer and not self._fill(sock):
            raise ConnectionClosed("the server closed the connection without answering")
        return self._read_until(sock, b"\r\n\r\n", "the answer's headers")

    def _read_exactly(self, sock: socket.socket, n: int) -> bytes:
        while len(self._buffer) < n:
            if not self._fill(sock):
                raise ProtocolError(
                    f"the connection closed after {len(self._buffer)} of {n} body bytes"
                )
        data = bytes(self._buffer[:n])
        del self._buffer[:n]
        return data

    def _read_chunked(self, sock: socket.socket) -> bytes:
        parts: list[bytes] = []
        while True:
            size_text = self._read_until(sock, b"\r\n", "a chunk-size line")
            size_text = size_text.split(b";", 1)[0].strip()
            try:
                size = int(size_text, 16)
            except ValueError as exc:
                raise ProtocolError(f"bad chunk size {size_text!r}") from exc
            if size == 0:
                while self._read_until(sock, b"\r\n", "the trailers"):  # to the empty line
                    pass
                return b"".join(parts)
            parts.append(self._read_exactly(sock, size))
            if self._read_exactly(sock, 2) != b"\r\n":
                raise ProtocolError("a chunk does not end with CRLF")

    def _read_to_end(self, sock: socket.socket) -> bytes:
        while self._fill(sock):
            pass
        data = bytes(self._buffer)
        self._buffer.clear()
        return data

    def _read_response(self, sock: socket.socket, method: str) -> Http1Response:
        while True:
            status, version, headers = _parse_head(self._read_head(sock))
            if not 100 <= status < 200 or status == 101:
                break  # 1xx (100 Continue) are interim answers: the real one follows
        tokens = {t.strip().lower() for t in headers.get("connection", "").split(",")}
        will_close = "close" in tokens or (version == "HTTP/1.0" and "keep-alive" not in tokens)
        if method == "HEAD" or status in (204, 304) or 100 <= status < 200:
            body = b""
        elif "chunked" in headers.get("transfer-encoding", "").lower():
            body = self._read_chunked(sock)
        elif "content-length" in headers:
            try:
                length = int(headers["content-length"])
            except ValueError as exc:
                raise ProtocolError(f"bad Content-Length {headers['content-length']!r}") from exc
            if length < 0:
                raise ProtocolError(f"bad Content-Length {length}")
            body = self._read_exactly(sock, length)
        else:  # framed by the end of the connection
            body, will_close = self._read_to_end(sock), True
        return Http1Response(status, headers, body, will_close)


def _parse_head(head: bytes) -> tuple[int, str, dict[str, str]]:
    """Status, HTTP version and headers of an answer's head (without the blank line)."""
    status_line, _, rest = head.partition(b"\r\n")
    parts = status_line.split(None, 2)
    if len(parts) < 2 or not parts[0].startswith(b"HTTP/1.") or not parts[1].isdigit():
        raise ProtocolError(f"not an HTTP/1.x status line: {status_line[:80]!r}")
    headers: dict[str, str] = {}
    for raw in rest.split(b"\r\n") if rest else []:
        name, colon, value = raw.decode("latin-1").partition(":")
        if not colon:
            raise ProtocolError(f"a header line without a colon: {raw[:80]!r}")
        key, text = name.strip().lower(), value.strip()
        headers[key] = f"{headers[key]}, {text}" if key in headers else text
    return int(parts[1]), parts[0].decode("latin-1"), headers
