"""The sim server's HTTP API: a thin Flask shell over the env core.

Bodies are validated by the ``shared_schemas`` models (pydantic's Rust JSON
parser), answers are serialised by them; every error leaves as an
``ErrorBody`` from the one place below that maps exceptions to statuses.
"""

from __future__ import annotations

import logging
from typing import TypeVar

import orjson
from flask import Flask, Response, current_app, request
from pydantic import BaseModel

from shared_schemas.auth import HEALTH_PATH, install_bearer_auth
from shared_schemas.config import DetectorLink, EnvConfig, ScenarioName
from shared_schemas.openapi import SIM_ROUTES, build_openapi
from shared_schemas.request_ids import install_request_context
from shared_schemas.responses import (
    JSON,
    install_error_handlers,
    json_response,
    read_body,
)
from shared_schemas.sim import (
    BatchStepRequest,
    EnvCreated,
    EnvList,
    Health,
    RenderQuery,
    ResetRequest,
    ServerInfo,
    ServerLimits,
    StepRequest,
    VehicleAttach,
    VehicleList,
)
from shared_schemas.version import PACKAGE_VERSION, PROTOCOL_VERSION
from shared_schemas.view import ViewSnapshot
from sim_server.env import ChaseEnv
from sim_server.errors import InvalidConfig, SimError
from sim_server.imaging import MEDIA_TYPES, OBSERVED_BOX_BGR, TRUE_BOX_BGR, draw_box, encode
from sim_server.mavlink_link import LinkAddress, LinkError
from sim_server.mavlink_vehicle import VehicleConfig, VehicleTable, vehicle_env_config
from sim_server.metrics import SimMetrics
from sim_server.registry import EnvRegistry, Reaper
from sim_server.settings import SimServerSettings
from sim_server.step_routes import STEP_BATCH_RULE, STEP_ONE_RULE, StepRoutes, Steps
from sim_server.view import VIEW_PATH, LiveView, page
from sim_server.wire import decode_body, encoded_answer, media_type, sim_error_answer
from sim_server.world import egl_available

log = logging.getLogger("chaser.sim")
DEFAULT_DETECTOR_URL = DetectorLink().url

M = TypeVar("M", bound=BaseModel)


def parse_body(model: type[M]) -> M:
    """The request body as ``model`` (``wire.decode_body``: empty means all defaults)."""
    data = read_body(current_app.config["MAX_CONTENT_LENGTH"])
    return decode_body(model, data, media_type(request.environ.get("CONTENT_TYPE")))


def respond(model: BaseModel) -> Response:
    """JSON, or MessagePack when the request's ``Accept`` asks for it (hot routes)."""
    media, data = encoded_answer(model, request.environ.get("HTTP_ACCEPT"))
    return Response(data, mimetype=media)


def describe(env_id: str, env: ChaseEnv) -> EnvCreated:
    observation_space, action_space = env.spaces()
    return EnvCreated(
        env_id=env_id,
        config=env.config,
        camera=env.camera.intrinsics(),
        observation_space=observation_space,
        action_space=action_space,
        protocol_version=PROTOCOL_VERSION,
    )


def with_server_detector(config: EnvConfig, url: str | None) -> EnvConfig:
    """The config with this server's detector URL where the client left the default.

    A trainer need not know where the detector runs (on another host, behind a
    Kubernetes Service): a sim server started with ``CHASER_DETECTOR_URL`` puts that
    URL in every env whose ``detector.url`` is the schema's default (the loopback
    detector, which the clients send when they name none). Any other URL is kept.
    """
    if url is None or config.detector.url != DEFAULT_DETECTOR_URL:
        return config
    link = config.detector.model_copy(update={"url": url})
    return config.model_copy(update={"detector": link})


def create_app(settings: SimServerSettings | None = None) -> Flask:
    settings = settings or SimServerSettings()
    app = Flask("chaser_sim")
    app.config["MAX_CONTENT_LENGTH"] = settings.max_body_bytes
    registry = EnvRegistry(settings.max_envs, settings.env_ttl_s)
    metrics = SimMetrics(lambda: len(registry), lambda: registry.reaped_total)
    reaper = Reaper(registry, settings.reap_interval_s)
    reaper.start()
    app.extensions["chaser_registry"] = registry
    app.extensions["chaser_reaper"] = reaper
    vehicles = VehicleTable()
    app.extensions["chaser_vehicles"] = vehicles
    view = LiveView()

    def attach(env_id: str, url: str, speedup: float, seed: int | None) -> None:
        config = VehicleConfig(url=url, speedup=speedup, seed=seed)
        try:
            vehicles.attach(env_id, lambda: registry.use(env_id), config)
        except LinkError as exc:
            raise InvalidConfig(f"url: {exc}") from exc

    for url in settings.mavlink:
        slot = registry.create(settings.mavlink_env or vehicle_env_config())
        attach(slot.env_id, url, settings.mavlink_speedup, settings.mavlink_seed)
        log.info("env %s flies as a MAVLink vehicle on %s", slot.env_id, url)

    steps = Steps(registry, vehicles, view, metrics, settings.max_batch)

    openapi = build_openapi("chaser sim server", PACKAGE_VERSION, SIM_ROUTES)

    # ---- cross-cutting ----------------------------------------------------------------

    access_log = logging.getLogger(f"{log.name}.access") if settings.access_log else None
    install_request_context(app, metrics.observe, access_log)
    install_bearer_auth(app, settings.token_value, public=(HEALTH_PATH, VIEW_PATH))
    if settings.step_routes == "wsgi":
        app.wsgi_app = StepRoutes(  # type: ignore[method-assign]
            app.wsgi_app,
            steps,
            settings.max_body_bytes,
            settings.token_value,
            metrics.observe,
            access_log,
            log,
        )

    app.register_error_handler(SimError, sim_error_answer)

    install_error_handlers(app, log)

    # ---- service --------------------------------------------------------------------

    @app.get("/healthz")
    def healthz() -> Response:
        return json_response(Health())

    @app.get("/v1/info")
    def info() -> Response:
        return json_response(
            ServerInfo(
                service="chaser-sim",
                version=PACKAGE_VERSION,
                protocol_version=PROTOCOL_VERSION,
                scenarios=list(ScenarioName),
                observation_modes=["oracle", "detector"],
                renderers=["tiny", "egl"] if egl_available() else ["tiny"],
                limits=ServerLimits(
                    max_envs=settings.max_envs,
                    env_ttl_s=settings.env_ttl_s,
                    max_body_bytes=settings.max_body_bytes,
                    max_batch=settings.max_batch,
                ),
                envs_active=len(registry),
            )
        )

    @app.get("/openapi.json")
    def openapi_doc() -> Response:
        return Response(orjson.dumps(openapi), mimetype=JSON)

    @app.get("/metrics")
    def metrics_text() -> Response:
        return Response(metrics.render(), mimetype="text/plain; version=0.0.4")

    # ---- envs ------------------------------------------------------------------------

    @app.post("/v1/envs")
    def create_env() -> Response:
        config = with_server_detector(parse_body(EnvConfig), settings.detector_url)
        slot = registry.create(config)
        return json_response(describe(slot.env_id, slot.env), 201)

    @app.get("/v1/envs")
    def list_envs() -> Response:
        return json_response(EnvList(envs=registry.summaries(), max_envs=settings.max_envs))

    @app.get("/v1/envs/<env_id>")
    def get_env(env_id: str) -> Response:
        with registry.use(env_id) as env:
            return json_response(describe(env_id, env))

    @app.delete("/v1/envs/<env_id>")
    def delete_env(env_id: str) -> Response:
        registry.delete(env_id)
        view.forget(env_id)
        vehicles.detach(env_id)
        return Response(status=204)

    @app.post("/v1/envs/<env_id>/reset")
    def reset_env(env_id: str) -> Response:
        body = parse_body(ResetRequest)
        with registry.use(env_id) as env:
            result = env.reset_wire(body.seed, body.scenario, body.waypoints)
            view.record(env_id, env.config, result)
        metrics.episodes.inc()
        return respond(result)

    # The step routes are answered by ``StepRoutes`` (plain WSGI, see step_routes.py);
    # Flask's two routes take the step requests it hands over (a chunked body, say).

    @app.post(STEP_ONE_RULE)
    def step_env(env_id: str) -> Response:
        return respond(steps.one(env_id, parse_body(StepRequest)))

    @app.post(STEP_BATCH_RULE)
    def step_batch() -> Response:
        return respond(steps.batch(parse_body(BatchStepRequest)))

    @app.get("/v1/envs/<env_id>/render")
    def render_env(env_id: str) -> Response:
        query = RenderQuery.model_validate(request.args.to_dict())
        with registry.use(env_id) as env:
            rgb = env.frame()
            box, seen = env.true_box_px, env.observed_box_px
        # The true box last, on top: where the two agree (the exact oracle) it is green.
        if query.boxes and seen is not None:
            rgb = draw_box(rgb, seen, OBSERVED_BOX_BGR)
        if query.boxes and box is not None:
            rgb = draw_box(rgb, box, TRUE_BOX_BGR)
        return Response(encode(rgb, query.format), mimetype=MEDIA_TYPES[query.format])

    # ---- live view ------------------------------------------------------------------------

    @app.get(VIEW_PATH)
    def view_page() -> Response:
        response = Response(page(), mimetype="text/html")
        response.headers["Content-Security-Policy"] = (
            "default-src 'self'; img-src 'self' blob:; style-src 'unsafe-inline'; "
            "script-src 'unsafe-inline'"
        )
        response.headers["Cache-Control"] = "no-store"
        return response

    @app.get("/v1/view")
    def view_state() -> Response:
        snapshot: ViewSnapshot = view.snapshot(s.env_id for s in registry.summaries())
        return json_response(snapshot)

    # ---- MAVLink vehicles ----------------------------------------------------------------

    @app.get("/v1/mavlink")
    def list_vehicles() -> Response:
        return json_response(VehicleList(vehicles=[v.status() for v in vehicles.all()]))

    @app.post("/v1/envs/<env_id>/mavlink")
    def attach_vehicle(env_id: str) -> Response:
        body = parse_body(VehicleAttach)
        registry.get(env_id)  # 404 before any socket is opened
        host = LinkAddress.parse(body.url).host
        if host not in settings.mavlink_hosts:
            raise InvalidConfig(
                f"url: host {host!r} is not one this server links to "
                f"({', '.join(settings.mavlink_hosts)}); see --mavlink-host"
            )
        attach(env_id, body.url, body.speedup, body.seed)
        return json_response(vehicles.get(env_id).status(), 201)

    @app.get("/v1/envs/<env_id>/mavlink")
    def vehicle_status(env_id: str) -> Response:
        registry.get(env_id)
        return json_response(vehicles.get(env_id).status())

    @app.delete("/v1/envs/<env_id>/mavlink")
    def detach_vehicle(env_id: str) -> Response:
        registry.get(env_id)
        vehicles.get(env_id)  # 404 when there is none
        vehicles.detach(env_id)
        return Response(status=204)

    return app
