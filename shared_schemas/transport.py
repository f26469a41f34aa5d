"""One kept-alive HTTP/1.1 connection to one service, with the project's retry rules.

Both lean clients (``trainer_client.sim_client``, ``detector_service.client``) send
through this, over ``shared_schemas.http1``: ``requests`` costs about a millisecond a
call on these machines and ``http.client`` ~0.2 ms, against a 0.5 ms env step or a
2 ms detection.

The rules, in the order a failure is met:

* nothing was sent (connection refused, name not resolved): wait the
  ``RetryPolicy``'s next pause and send again, until the pauses run out;
* a kept-alive socket found closed (the server's keep-alive timeout closed it while
  idle): reopen and send once more at once; after that, a request that broke mid-way
  is sent again only if it is ``idempotent`` (a detection is, a sim step is not: a
  server that died in the middle of one has lost its envs anyway);
* anything else (a timeout included): give up at once.

Giving up raises ``TransportError`` with the reason; each client turns it into its
own "service unavailable" error. One instance serialises its requests (a lock), and
after a fork the child opens its own connection.
"""

from __future__ import annotations

import os
import socket
import ssl
import threading
import time
import urllib.parse

from pydantic import BaseModel, Field

from shared_schemas.http1 import Http1Connection

# The kept-alive socket was closed by the server while idle: reopen and send again
# (``http1.ConnectionClosed`` is a ``ConnectionResetError``).
RECONNECT_ERRORS = (ConnectionResetError, BrokenPipeError)
# Nothing was sent: safe to retry any request after a pause.
NOT_SENT_ERRORS = (ConnectionRefusedError, socket.gaierror)


class RetryPolicy(BaseModel):
    """How long a client keeps trying a server that does not answer."""

    attempts: int = Field(4, ge=1, le=100, description="tries per request")
    backoff_s: float = Field(0.1, gt=0, le=60, description="first pause; doubles each try")
    max_backoff_s: float = Field(2.0, gt=0, le=600)

    def pauses(self) -> list[float]:
        """The pauses between tries, in order."""
        return [min(self.max_backoff_s, self.backoff_s * 2**i) for i in range(self.attempts - 1)]


class TransportError(Exception):
    """No answer came: ``reason`` says why (the exception type and its message)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class KeepAliveTransport:
    """``send(method, path, body, headers)`` → ``(status, content type, body)``."""

    def __init__(
        self, url: str, timeout_s: float, retry: RetryPolicy | None, idempotent: bool
    ) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"expected http(s)://host:port, got {url!r}")
        self.url = url.rstrip("/")
        self.https = parts.scheme == "https"
        self.host = parts.hostname
        self.port = parts.port or (443 if self.https else 80)
        self.prefix = parts.path.rstrip("/")
        """A path before every route: a server behind a proxy at https://host/sim1/."""
        self.timeout_s = timeout_s
        self.retry = retry or RetryPolicy()
        self.idempotent = idempotent
        self._conn: Http1Connection | None = None
        self._pid = os.getpid()
        self._lock = threading.Lock()

    def connection(self) -> Http1Connection:
        if self._pid != os.getpid():  # forked: the parent's socket is not ours to use
            self._conn, self._pid = None, os.getpid()
        if self._conn is None:
            # The system's trust store, or SSL_CERT_FILE / SSL_CERT_DIR where they are set.
            tls = ssl.create_default_context() if self.https else None
            self._conn = Http1Connection(self.host, self.port, self.timeout_s, tls)
        return self._conn

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def send(
        self,
        method: str,
        path: str,
        body: bytes | memoryview | None,
        headers: dict[str, str],
    ) -> tuple[int, str, bytes]:
        pauses = self.retry.pauses()
        reopened = False
        with self._lock:
            while True:
                conn = self.connection()
                try:
                    response = conn.request(method, self.prefix + path, body, headers)
                except RECONNECT_ERRORS as exc:
                    self.close()
                    if not reopened:  # a kept-alive socket the server closed while idle
                        reopened = True
                        continue
                    if not (self.idempotent and pauses):
                        raise TransportError(f"{type(exc).__name__}: {exc}") from exc
                    time.sleep(pauses.pop(0))
                    continue
                except NOT_SENT_ERRORS as exc:
                    self.close()
                    if not pauses:
                        raise TransportError(f"{type(exc).__name__}: {exc}") from exc
                    time.sleep(pauses.pop(0))
                    continue
                except OSError as exc:  # timeouts and unparsable answers included
                    self.close()
                    raise TransportError(f"{type(exc).__name__}: {exc}") from exc
                if response.will_close:
                    self.close()
                return response.status, response.header("Content-Type"), response.body
