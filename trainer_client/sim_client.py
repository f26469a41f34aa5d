"""A lean HTTP client of the sim server, built on the shared wire models.

``http.client`` over one keep-alive connection: the ``requests`` stack costs
about 1.2 ms a call on these machines, which would dominate a 0.3 ms env step.
Bodies are built and parsed by the ``shared_schemas`` models (pydantic's Rust
JSON), so the client and the server cannot disagree about the format.
"""

from __future__ import annotations

import http.client
import urllib.parse
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from shared_schemas.config import EnvConfig, ScenarioName, Waypoint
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

M = TypeVar("M", bound=BaseModel)

RECONNECT_ERRORS = (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError)


class SimClientError(Exception):
    """The server answered with an error status."""

    def __init__(self, status: int, body: ErrorBody | None, raw: bytes) -> None:
        detail = body.message if body else raw[:200].decode(errors="replace")
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.body = body


class SimClient:
    def __init__(self, base_url: str, timeout_s: float = 30.0) -> None:
        url = urllib.parse.urlsplit(base_url)
        if url.scheme != "http" or not url.hostname:
            raise ValueError(f"expected http://host:port, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.host = url.hostname
        self.port = url.port or 80
        self.timeout_s = timeout_s
        self._conn: http.client.HTTPConnection | None = None

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
        return self._conn

    def request(
        self, method: str, path: str, body: bytes | None = None, content_type: str | None = None
    ) -> tuple[int, str, bytes]:
        """One request; a keep-alive connection the server closed is reopened once."""
        headers = {"Content-Type": content_type} if content_type else {}
        for attempt in (0, 1):
            conn = self._connection()
            try:
                conn.request(method, path, body=body, headers=headers)
                response = conn.getresponse()
                data = response.read()
            except RECONNECT_ERRORS:
                self.close()
                if attempt:
                    raise
                continue
            except (OSError, http.client.HTTPException):
                self.close()
                raise
            if response.will_close:
                self.close()
            return response.status, response.getheader("Content-Type", ""), data
        raise AssertionError("unreachable")

    def _call(
        self, method: str, path: str, model: type[M] | None, body: BaseModel | None = None
    ) -> M | None:
        payload = body.model_dump_json(exclude_none=True).encode() if body is not None else None
        status, _, data = self.request(
            method, path, payload, "application/json" if payload else None
        )
        if status >= 400:
            try:
                error = ErrorBody.model_validate_json(data)
            except ValidationError:
                error = None
            raise SimClientError(status, error, data)
        return model.model_validate_json(data) if model is not None else None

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
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> SimClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
