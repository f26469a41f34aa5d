"""A lean HTTP client of the sim server, built on the shared wire models.

One kept-alive HTTP/1.1 connection (``shared_schemas.transport`` over
``shared_schemas.http1``, with ``RetryPolicy``, shared with the detector's client):
the ``requests`` stack costs about 1 ms a call on these machines and ``http.client``
~0.2 ms, against a 0.5 ms env step.
Bodies are built and parsed by the ``shared_schemas`` models (pydantic's Rust
JSON), so the client and the server cannot disagree about the format.

Connection failures are retried with exponential backoff only where the request
cannot have reached the server (connection refused). A kept-alive socket found
closed is reopened and the request sent once more: that is the server having closed
an idle connection (its keep-alive timeout); a server that died in the middle of a
request has lost its envs anyway. Any other failure is not retried.
When the retries run out the client raises ``SimUnavailable``, which the vector
env turns into "move these envs to another server".

``encoding="msgpack"`` sends MessagePack bodies and asks for MessagePack answers
(reset, step, batch; ``shared_schemas.encoding``): about 40 % fewer bytes, for slow
links; on loopback JSON is the faster (``bench/sim_throughput.py`` has both).

Every request carries the shared bearer token when there is one: the ``token``
argument, by default ``CHASER_TOKEN`` from the environment (``shared_schemas.auth``).
``https://`` URLs (a TLS reverse proxy in front of a server on another host) are
verified against the system's CAs, or ``SSL_CERT_FILE`` for a private CA.
"""

from __future__ import annotations

import urllib.parse
from typing import Literal, TypeVar

from pydantic import BaseModel, ValidationError

from shared_schemas.auth import auth_headers, resolve_token
from shared_schemas.config import EnvConfig, ScenarioName, Waypoint
from shared_schemas.encoding import JSON, MSGPACK, pack, validate
from shared_schemas.http1 import Http1Connection
from shared_schemas.sim import (
    BatchStepItem,
    BatchStepRequest,
    BatchStepResponse,
    EnvCreated,
    EnvList,
    ErrorBody,
    Health,
    ResetRequest,
    ResetResponse,
    ServerInfo,
    StepRequest,
    StepResult,
)
from shared_schemas.transport import KeepAliveTransport, RetryPolicy, TransportError

M = TypeVar("M", bound=BaseModel)


class SimUnavailable(Exception):
    """The server could not be reached (or stopped answering) after the retries."""

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(f"sim server {url} unavailable: {reason}")
        self.url = url
        self.reason = reason


class SimClientError(Exception):
    """The server answered with an error status."""

    def __init__(self, status: int, body: ErrorBody | None, raw: bytes) -> None:
        detail = body.message if body else raw[:200].decode(errors="replace")
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.body = body


class SimClient:
    """One sim server over one kept-alive connection; ``token=None`` reads ``CHASER_TOKEN``
    (``""`` sends none)."""

    def __init__(
        self,
        base_url: str,
        timeout_s: float = 30.0,
        retry: RetryPolicy | None = None,
        token: str | None = None,
        encoding: Literal["json", "msgpack"] = "json",
    ) -> None:
        # A step broken mid-way may have been applied: it is not sent again.
        self.transport = KeepAliveTransport(base_url, timeout_s, retry, idempotent=False)
        self.base_url = self.transport.url
        self.timeout_s = timeout_s
        self._auth = auth_headers(resolve_token(token))
        self.encoding = encoding
        """Bodies of every request, and answers of reset and step: ``shared_schemas.encoding``."""
        self._media = MSGPACK if encoding == "msgpack" else JSON
        if encoding == "msgpack":
            self._auth = {**self._auth, "Accept": MSGPACK}

    def _connection(self) -> Http1Connection:
        return self.transport.connection()

    def request(
        self, method: str, path: str, body: bytes | None = None, content_type: str | None = None
    ) -> tuple[int, str, bytes]:
        """One request, retried while it cannot have reached the server.

        Raises ``SimUnavailable`` when the server is unreachable after the retries,
        or when the connection broke after the request may have been applied.
        """
        headers = {"Content-Type": content_type} if content_type else {}
        headers.update(self._auth)
        try:
            return self.transport.send(method, path, body, headers)
        except TransportError as exc:
            raise SimUnavailable(self.base_url, exc.reason) from exc

    def _call(
        self, method: str, path: str, model: type[M] | None, body: BaseModel | None = None
    ) -> M | None:
        payload = None
        if body is not None:
            if self._media == MSGPACK:
                payload = pack(body, exclude_none=True)
            else:
                payload = body.model_dump_json(exclude_none=True).encode()
        status, media, data = self.request(method, path, payload, self._media if payload else None)
        if status >= 400:
            try:
                error = ErrorBody.model_validate_json(data)
            except ValidationError:
                error = None
            raise SimClientError(status, error, data)
        if model is None:
            return None
        return validate(model, data, media.split(";", 1)[0].strip())

    def _get(self, method: str, path: str, model: type[M], body: BaseModel | None = None) -> M:
        result = self._call(method, path, model, body)
        assert result is not None
        return result

    def health(self) -> Health:
        return self._get("GET", "/healthz", Health)

    def info(self) -> ServerInfo:
        return self._get("GET", "/v1/info", ServerInfo)

    def create_env(self, config: EnvConfig | None = None) -> EnvCreated:
        return self._get("POST", "/v1/envs", EnvCreated, config or EnvConfig())

    def list_envs(self) -> EnvList:
        return self._get("GET", "/v1/envs", EnvList)

    def delete_env(self, env_id: str) -> None:
        self._call("DELETE", f"/v1/envs/{env_id}", None)

    def reset(
        self,
        env_id: str,
        seed: int | None = None,
        scenario: ScenarioName | None = None,
        waypoints: list[Waypoint] | None = None,
    ) -> ResetResponse:
        body = ResetRequest(seed=seed, scenario=scenario, waypoints=waypoints)
        return self._get("POST", f"/v1/envs/{env_id}/reset", ResetResponse, body)

    def step(self, env_id: str, action: list[float]) -> StepResult:
        return self._get("POST", f"/v1/envs/{env_id}/step", StepResult, StepRequest(action=action))

    def step_batch(self, actions: dict[str, list[float]]) -> BatchStepResponse:
        items = [BatchStepItem(env_id=k, action=a) for k, a in actions.items()]
        return self._get("POST", "/v1/step", BatchStepResponse, BatchStepRequest(items=items))

    def render(self, env_id: str, fmt: str = "png", boxes: bool = False) -> bytes:
        query = urllib.parse.urlencode({"format": fmt, "boxes": str(boxes).lower()})
        status, _, data = self.request("GET", f"/v1/envs/{env_id}/render?{query}")
        if status >= 400:
            raise SimClientError(status, None, data)
        return data

    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> SimClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
