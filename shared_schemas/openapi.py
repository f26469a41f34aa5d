"""OpenAPI 3.1 documents generated from the wire models and a route table.

Each service declares its routes once, as ``Route`` rows naming the pydantic
models they take and give; the document served at ``/openapi.json`` is built
from those rows, and a test checks the Flask app serves exactly these routes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from shared_schemas.config import EnvConfig
from shared_schemas.detector import (
    IMAGE_TYPES,
    RAW_TYPES,
    BatchDetectQuery,
    BatchDetectResponse,
    DetectorInfo,
    DetectQuery,
    DetectResponse,
)
from shared_schemas.encoding import JSON, MSGPACK
from shared_schemas.sim import (
    BatchStepRequest,
    BatchStepResponse,
    EnvCreated,
    EnvList,
    ErrorBody,
    Health,
    RenderQuery,
    ResetRequest,
    ResetResponse,
    ServerInfo,
    StepRequest,
    StepResult,
    VehicleAttach,
    VehicleList,
    VehicleStatus,
)
from shared_schemas.version import PROTOCOL_VERSION
from shared_schemas.view import ViewSnapshot

REF = "#/components/schemas/{model}"
BEARER = "bearerToken"


@dataclass(frozen=True)
class Route:
    """One endpoint: path in OpenAPI form (``/v1/envs/{env_id}``) and its models."""

    method: str
    path: str
    summary: str
    response: type[BaseModel] | None = None
    request: type[BaseModel] | None = None
    query: type[BaseModel] | None = None
    status: int = 200
    errors: tuple[int, ...] = ()
    content: str = "application/json"
    """Media type of the success body (``image/png`` for frames, text for metrics)."""
    alternatives: tuple[str, ...] = field(default=())
    body_types: tuple[str, ...] = ()
    """Media types of a binary request body (an image), for routes without a JSON ``request``."""
    public: bool = False
    """Open without the bearer token even when the service has one (``shared_schemas.auth``)."""
    msgpack: bool = False
    """Answers MessagePack when asked (``Accept``); every JSON request body may be
    MessagePack instead (``shared_schemas.encoding``)."""


ENV_ERRORS = (404, 422)
BODY_ERRORS = (400, 413, 415, 422)

SIM_ROUTES: tuple[Route, ...] = (
    Route("get", "/healthz", "Liveness probe (never needs a token)", Health, public=True),
    Route("get", "/v1/info", "Version, scenarios, observation modes, limits", ServerInfo),
    Route("get", "/openapi.json", "This document", content="application/json"),
    Route("get", "/metrics", "Prometheus metrics", content="text/plain"),
    Route(
        "post",
        "/v1/envs",
        "Create an env (every config field optional)",
        EnvCreated,
        request=EnvConfig,
        status=201,
        errors=(*BODY_ERRORS, 503),
    ),
    Route("get", "/v1/envs", "List the envs of this server", EnvList),
    Route("get", "/v1/envs/{env_id}", "Describe one env", EnvCreated, errors=(404,)),
    Route(
        "delete",
        "/v1/envs/{env_id}/mavlink",
        "Stop the env's MAVLink vehicle (the env stays)",
        status=204,
        errors=(404,),
    ),
    Route(
        "delete",
        "/v1/envs/{env_id}",
        "Delete an env (and its MAVLink vehicle)",
        status=204,
        errors=(404,),
    ),
    Route(
        "post",
        "/v1/envs/{env_id}/reset",
        "Start an episode",
        ResetResponse,
        request=ResetRequest,
        errors=(*ENV_ERRORS, *BODY_ERRORS),
        msgpack=True,
    ),
    Route(
        "post",
        "/v1/envs/{env_id}/step",
        "One control step",
        StepResult,
        request=StepRequest,
        errors=(*ENV_ERRORS, *BODY_ERRORS, 409),
        msgpack=True,
    ),
    Route(
        "post",
        "/v1/step",
        "One control step for each of many envs of this server",
        BatchStepResponse,
        request=BatchStepRequest,
        errors=(*ENV_ERRORS, *BODY_ERRORS, 409),
        msgpack=True,
    ),
    Route(
        "get",
        "/v1/envs/{env_id}/render",
        "The chaser's camera frame as PNG or JPEG",
        query=RenderQuery,
        content="image/png",
        alternatives=("image/jpeg",),
        errors=(*ENV_ERRORS, 409),
    ),
    Route(
        "post",
        "/v1/envs/{env_id}/mavlink",
        "Fly the env's chaser as a MAVLink vehicle (ArduCopter in GUIDED) on a link",
        VehicleStatus,
        request=VehicleAttach,
        status=201,
        errors=(*ENV_ERRORS, *BODY_ERRORS, 409),
    ),
    Route(
        "get",
        "/v1/envs/{env_id}/mavlink",
        "The env's MAVLink vehicle: mode, arming, pose, latest chase observation",
        VehicleStatus,
        errors=(404,),
    ),
    Route("get", "/v1/mavlink", "Every MAVLink vehicle of this server", VehicleList),
    Route(
        "get",
        "/view",
        "Live view page: every env's camera with its boxes and reward terms "
        "(static; it sends the token itself)",
        content="text/html",
        public=True,
    ),
    Route("get", "/v1/view", "Each env's latest step, for the live view", ViewSnapshot),
)


DETECTOR_ROUTES: tuple[Route, ...] = (
    Route("get", "/healthz", "Liveness probe (never needs a token)", Health, public=True),
    Route("get", "/v1/info", "Model, input types, classes, limits, version", DetectorInfo),
    Route("get", "/openapi.json", "This document", content="application/json"),
    Route("get", "/metrics", "Prometheus metrics", content="text/plain"),
    Route(
        "post",
        "/v1/detect",
        "Boxes of one image sent as the raw body (PNG, JPEG, or raw RGB with width/height)",
        DetectResponse,
        query=DetectQuery,
        body_types=IMAGE_TYPES,
        errors=BODY_ERRORS,
    ),
    Route(
        "post",
        "/v1/detect/batch",
        "Boxes of count raw RGB frames of one size, sent back to back as the body",
        BatchDetectResponse,
        query=BatchDetectQuery,
        body_types=RAW_TYPES,
        errors=BODY_ERRORS,
    ),
)


def _query_parameters(model: type[BaseModel]) -> list[dict[str, Any]]:
    schema = model.model_json_schema()
    required = set(schema.get("required", []))
    return [
        {"name": name, "in": "query", "required": name in required, "schema": prop}
        for name, prop in schema.get("properties", {}).items()
    ]


def build_openapi(title: str, version: str, routes: tuple[Route, ...]) -> dict[str, Any]:
    """The OpenAPI 3.1 document of ``routes``; component schemas from pydantic."""
    models: set[type[BaseModel]] = {ErrorBody}
    for r in routes:
        models.update(m for m in (r.request, r.response) if m is not None)
    ordered = sorted(models, key=lambda m: m.__name__)
    _, schema = models_json_schema([(m, "validation") for m in ordered], ref_template=REF)
    paths: dict[str, dict[str, Any]] = {}
    for r in routes:
        op: dict[str, Any] = {"summary": r.summary, "operationId": _operation_id(r)}
        params = [
            {"name": name, "in": "path", "required": True, "schema": {"type": "string"}}
            for name in _path_params(r.path)
        ]
        if r.query is not None:
            params += _query_parameters(r.query)
        if params:
            op["parameters"] = params
        if r.request is not None:
            op["requestBody"] = {
                # An empty body reads as ``{}``: optional exactly when every field is.
                "required": any(f.is_required() for f in r.request.model_fields.values()),
                "content": {t: {"schema": _ref(r.request)} for t in (JSON, MSGPACK)},
            }
        elif r.body_types:
            binary = {"type": "string", "format": "binary"}
            op["requestBody"] = {
                "required": True,
                "content": {t: {"schema": binary} for t in r.body_types},
            }
        responses: dict[str, Any] = {}
        if r.status == 204:
            responses["204"] = {"description": "done"}
        elif r.response is not None:
            answers = (r.content, MSGPACK) if r.msgpack else (r.content,)
            responses[str(r.status)] = {
                "description": "ok",
                "content": {t: {"schema": _ref(r.response)} for t in answers},
            }
        else:
            types = (r.content, *r.alternatives)
            body = {"type": "string"} if r.content.startswith("text") else {"type": "object"}
            if r.content.startswith("image"):
                body = {"type": "string", "format": "binary"}
            responses[str(r.status)] = {
                "description": "ok",
                "content": {t: {"schema": body} for t in types},
            }
        errors = set(r.errors)
        if not r.public:
            # The token is optional per deployment: no security, or the bearer token.
            op["security"] = [{}, {BEARER: []}]
            errors.add(401)
        for status in sorted(errors):
            responses[str(status)] = {
                "description": "error",
                "content": {"application/json": {"schema": _ref(ErrorBody)}},
            }
        op["responses"] = responses
        paths.setdefault(r.path, {})[r.method] = op
    return {
        "openapi": "3.1.0",
        "info": {"title": title, "version": version, "x-protocol-version": PROTOCOL_VERSION},
        "paths": paths,
        "components": {
            "schemas": schema.get("$defs", {}),
            "securitySchemes": {
                BEARER: {
                    "type": "http",
                    "scheme": "bearer",
                    "description": "CHASER_TOKEN, required when the service is given one",
                }
            },
        },
    }


def _ref(model: type[BaseModel]) -> dict[str, str]:
    return {"$ref": REF.format(model=model.__name__)}


def _path_params(path: str) -> list[str]:
    return [part[1:-1] for part in path.split("/") if part.startswith("{")]


def _operation_id(r: Route) -> str:
    words = [w.strip("{}") for w in r.path.strip("/").split("/") if w]
    return "_".join([r.method, *words]).replace(".", "_")


def flask_rule(path: str) -> str:
    """``/v1/envs/{env_id}`` as Flask writes it: ``/v1/envs/<env_id>``."""
    return "/".join(f"<{p[1:-1]}>" if p.startswith("{") else p for p in path.split("/"))
