"""The sim server's exceptions, each carrying the HTTP status it maps to.

The env core raises these without knowing about HTTP; ``wire.sim_error_answer`` turns
any of them into an ``ErrorBody``, for the Flask app and the step routes alike.
"""

from __future__ import annotations


class SimError(Exception):
    """Base of every error the sim server reports to a client."""

    status = 500
    code = "internal_error"


class EnvNotFound(SimError):
    status = 404
    code = "env_not_found"

    def __init__(self, env_id: str) -> None:
        super().__init__(f"no env with id {env_id!r} (it may have been deleted or reaped)")
        self.env_id = env_id


class CapacityExceeded(SimError):
    status = 503
    code = "capacity_exceeded"


class InvalidConfig(SimError):
    """A request that is well-formed but asks for something the env cannot do."""

    status = 422
    code = "invalid_config"


class InvalidBody(SimError):
    """A body that is not one value of its declared encoding (JSON's twin is pydantic's
    ``json_invalid``, answered as ``invalid_json`` by the shared handlers)."""

    status = 400
    code = "invalid_body"


class UnsupportedMediaType(SimError):
    status = 415
    code = "unsupported_media_type"


class RendererUnavailable(SimError):
    status = 422
    code = "renderer_unavailable"


class EpisodeOver(SimError):
    """A step on an env whose episode ended (or never started): reset it first."""

    status = 409
    code = "needs_reset"


class DetectorUnavailable(SimError):
    """The ``detector`` observation mode could not get an answer from its service.

    The step that needed it has already moved the physics, so its episode is ended:
    reset once the detector is back (other envs on the server are not touched).
    """

    status = 503
    code = "detector_unavailable"

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(
            f"detector service at {url} unavailable ({reason}); this env's episode was "
            "ended: reset it once the detector is back"
        )
        self.url = url


class DetectorRefused(DetectorUnavailable):
    """The detector service answered the sim's frame with a 4xx (e.g. a frame over its
    pixel limit): a configuration mismatch between the two services."""

    status = 502
    code = "detector_refused"
