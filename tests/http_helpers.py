"""Raw HTTP for the service tests: exactly the bytes and headers a test writes."""

from __future__ import annotations

import http.client
import json
import re
import urllib.parse
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

TIMEOUT_S = 10.0


@dataclass(frozen=True)
class Reply:
    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


def raw(
    url: str,
    method: str,
    path: str,
    body: bytes | Iterable[bytes] | None = None,
    content_type: str | None = None,
    headers: dict[str, str] | None = None,
) -> Reply:
    """One request on its own connection: exactly these bytes, this content type.

    An iterable body goes out with ``Transfer-Encoding: chunked`` (no Content-Length).
    """
    parts = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname or "127.0.0.1", parts.port, timeout=TIMEOUT_S)
    try:
        sent = dict(headers or {})
        if content_type:
            sent["Content-Type"] = content_type
        cut_short: OSError | None = None
        try:
            conn.request(method, path, body=body, headers=sent)
        except (BrokenPipeError, ConnectionResetError) as exc:
            # A server may answer (a 413, say) and close before the whole body is
            # sent: like curl, still read the answer it sent.
            cut_short = exc
        try:
            resp = conn.getresponse()
        except (http.client.HTTPException, OSError) as exc:
            raise exc from cut_short
        return Reply(resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read())
    finally:
        conn.close()


def metrics_text(url: str) -> str:
    """The service's ``/metrics``, checked to be Prometheus text."""
    reply = raw(url, "GET", "/metrics")
    assert reply.status == 200
    assert reply.headers["content-type"].startswith("text/plain")
    return reply.body.decode()


def metric(text: str, name: str) -> float:
    match = re.search(rf"^{re.escape(name)} (\S+)$", text, re.MULTILINE)
    assert match, f"{name} not in /metrics"
    return float(match.group(1))
