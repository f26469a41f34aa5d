"""The optional shared bearer token that every service checks and every client sends.

When services span hosts, one secret (``CHASER_TOKEN``) guards every endpoint but the
public ones (``/healthz``, so that Docker, Kubernetes and load balancers can probe
without it, and the sim's ``/view`` shell, which holds no data and sends the token
itself). One check for both Flask apps and one way to build the header for both
clients, so the sim, the detector, the trainer and the sim's own detector calls
cannot drift apart. The token is compared with ``hmac.compare_digest`` so the time
taken says nothing about how much of a guess was right. An unset or empty token
means no check at all: the loopback default stays as easy as before.
"""

from __future__ import annotations

import hmac
import os
from collections.abc import Iterable, Mapping

from flask import Flask, Response, request

from shared_schemas.responses import error_response

TOKEN_ENV = "CHASER_TOKEN"
"""The one environment variable holding the shared token, read by services and clients."""
HEALTH_PATH = "/healthz"
SCHEME = "Bearer"


def token_from_env(environ: Mapping[str, str] | None = None) -> str | None:
    """``CHASER_TOKEN`` from the environment; ``None`` when unset or empty (no auth)."""
    value = (os.environ if environ is None else environ).get(TOKEN_ENV, "").strip()
    return value or None


def resolve_token(token: str | None) -> str | None:
    """A client's token argument: ``None`` means "from ``CHASER_TOKEN``", ``""`` means none."""
    if token is None:
        return token_from_env()
    return token.strip() or None


def auth_headers(token: str | None) -> dict[str, str]:
    """The header a client adds to every request (nothing when there is no token)."""
    return {"Authorization": f"{SCHEME} {token}"} if token else {}


def presented_token(header: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, else ``None``."""
    if not header:
        return None
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() != SCHEME.lower() or not value.strip():
        return None
    return value.strip()


def token_matches(presented: str | None, expected: str) -> bool:
    """Constant-time equality (on bytes, so non-ASCII tokens are compared too)."""
    if presented is None:
        return False
    return hmac.compare_digest(presented.encode(), expected.encode())


def unauthorized(reason: str, invalid: bool) -> Response:
    """401 with an ``ErrorBody`` and the challenge RFC 6750 asks for."""
    response = error_response("unauthorized", reason, 401, [])
    challenge = f'{SCHEME} realm="chaser"'
    if invalid:
        challenge += ', error="invalid_token"'
    response.headers["WWW-Authenticate"] = challenge
    return response


def refusal(authorization: str | None, expected: str) -> Response | None:
    """The 401 for a request with this ``Authorization`` header, or ``None`` to let it in."""
    presented = presented_token(authorization)
    if presented is None:
        return unauthorized(
            f"this service needs 'Authorization: {SCHEME} <token>' ({TOKEN_ENV})", False
        )
    if not token_matches(presented, expected):
        return unauthorized("the bearer token is not this service's", True)
    return None


def install_bearer_auth(
    app: Flask, token: str | None, public: Iterable[str] = (HEALTH_PATH,)
) -> None:
    """Refuse every request to ``app`` but those to ``public`` paths without the token.

    Runs before the route (and before any body is read), so an unauthenticated
    client learns nothing about envs, routes or limits: an unknown path is a 401 too.
    Does nothing when ``token`` is ``None`` or empty.
    """
    if not token:
        return
    expected = token
    open_paths = frozenset(public)

    @app.before_request
    def _check_token() -> Response | None:
        if request.path in open_paths:
            return None
        return refusal(request.environ.get("HTTP_AUTHORIZATION"), expected)
