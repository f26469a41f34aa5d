"""Settings from environment variables: how containers and Kubernetes configure services.

The scheme, one rule for every service: the field ``f`` of a service's settings model
is read from ``CHASER_<SERVICE>_<F>`` (``max_envs`` of the sim: ``CHASER_SIM_MAX_ENVS``),
except the names several components share, which have one name everywhere:
``CHASER_TOKEN`` (the bearer token), ``CHASER_DETECTOR_URL`` (where the detector is)
and ``CHASER_SIMS`` (where the sims are). List fields are comma-separated. Command-line
flags beat the environment, which beats the model's defaults; the model validates the
result, so a bad variable fails like a bad flag, naming its field.
"""

from __future__ import annotations

import os
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, Self

from pydantic import BaseModel, SecretStr


def env_names(
    model: type[BaseModel], prefix: str, aliases: Mapping[str, str] | None = None
) -> dict[str, str]:
    """Field name → environment variable, for every field settable from the environment.

    Fields whose type is itself a model (nested config) are left to files and flags.
    """
    aliases = aliases or {}
    names: dict[str, str] = {}
    for name, info in model.model_fields.items():
        if _is_model(info.annotation):
            continue
        names[name] = aliases.get(name, f"{prefix}{name.upper()}")
    return names


def read_env(
    model: type[BaseModel],
    prefix: str,
    aliases: Mapping[str, str] | None = None,
    environ: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The fields the environment sets (empty values count as unset), not yet validated."""
    environ = os.environ if environ is None else environ
    fields: dict[str, Any] = {}
    for name, variable in env_names(model, prefix, aliases).items():
        raw = environ.get(variable, "").strip()
        if not raw:
            continue
        annotation = model.model_fields[name].annotation
        fields[name] = _split(raw) if _is_list(annotation) else raw
    return fields


def _split(raw: str) -> list[str]:
    return [item.strip() for item in raw.split(",") if item.strip()]


def _args(annotation: Any) -> tuple[Any, ...]:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return tuple(a for a in typing.get_args(annotation) if a is not type(None))
    return (annotation,)


def _is_list(annotation: Any) -> bool:
    return any(typing.get_origin(a) in (list, tuple) for a in _args(annotation))


def _is_model(annotation: Any) -> bool:
    return any(isinstance(a, type) and issubclass(a, BaseModel) for a in _args(annotation))


class EnvSettings(BaseModel):
    """A service's settings, readable from the environment by the rule above.

    Subclasses name their ``env_prefix`` (``CHASER_SIM_``) and the shared names of
    some fields (``env_aliases``: ``{"token": "CHASER_TOKEN"}``).
    """

    env_prefix: ClassVar[str] = ""
    env_aliases: ClassVar[dict[str, str]] = {}

    @classmethod
    def from_env(
        cls, overrides: Mapping[str, Any] | None = None, environ: Mapping[str, str] | None = None
    ) -> Self:
        """Defaults, then the environment, then ``overrides`` (the command line's flags)."""
        fields = read_env(cls, cls.env_prefix, cls.env_aliases, environ)
        fields.update(overrides or {})
        return cls.model_validate(fields)

    @classmethod
    def env_names(cls) -> dict[str, str]:
        """Field → the environment variable it is read from."""
        return env_names(cls, cls.env_prefix, cls.env_aliases)

    @property
    def token_value(self) -> str | None:
        """The bearer token, where the settings have one and it is set."""
        token = getattr(self, "token", None)
        return token.get_secret_value() if isinstance(token, SecretStr) else None
