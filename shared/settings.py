"""Service settings: ``CABBAGE_*`` environment variables over an optional YAML file over defaults.

Each service subclasses :class:`ServiceSettings` with its own fields. The YAML file is named by
``CABBAGE_CONFIG`` or ``--config``; a key in it is a field name (``robot: r2``). Lists may be given
in the environment as comma-separated strings (``CABBAGE_ZENOH_CONNECT=tcp/10.0.0.2:7447,tcp/...``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, PydanticBaseSettingsSource, SettingsConfigDict


class ConfigFileError(ValueError):
    """The YAML settings file is missing, unreadable or not a mapping."""


def _read_yaml(path: str | os.PathLike) -> dict[str, Any]:
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text()) or {}
    except OSError as exc:
        raise ConfigFileError(f"{p}: cannot read settings file ({exc.strerror})") from exc
    except yaml.YAMLError as exc:
        raise ConfigFileError(f"{p}: not valid YAML ({exc})") from exc
    if not isinstance(doc, dict):
        raise ConfigFileError(f"{p}: settings file must hold a mapping, not {type(doc).__name__}")
    return doc


class _YamlSource(PydanticBaseSettingsSource):
    def get_field_value(self, field, field_name):  # pragma: no cover - unused by __call__
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        path = os.environ.get("CABBAGE_CONFIG")
        if not path:
            return {}
        doc = _read_yaml(path)
        known = set(self.settings_cls.model_fields)
        return {k: v for k, v in doc.items() if k in known}


CsvList = Annotated[list[str], NoDecode]


class BusSettings(BaseSettings):
    """How to reach the Zenoh network."""

    model_config = SettingsConfigDict(env_prefix="CABBAGE_", extra="ignore")

    zenoh_mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh session mode")
    zenoh_connect: CsvList = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/127.0.0.1:7447")
    zenoh_listen: CsvList = Field(default_factory=list, description="endpoints to listen on (peer default: tcp/127.0.0.1:0)")
    zenoh_config: str | None = Field(None, description="a Zenoh JSON5 config file; replaces the fields above")
    zenoh_multicast: bool = Field(False, description="multicast scouting (off unless asked)")
    zenoh_shm: bool = Field(True, description="Zenoh shared memory for large payloads")
    zenoh_open_timeout_s: float = Field(60.0, ge=0, description="client mode: keep trying to reach a router this long at start")

    @field_validator("zenoh_connect", "zenoh_listen", mode="before")
    @classmethod
    def _csv(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [s.strip() for s in v.split(",") if s.strip()]
        return v

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        return init_settings, env_settings, _YamlSource(settings_cls)


class ServiceSettings(BusSettings):
    """Settings every service has."""

    robot: str = Field("robot1", description="robot name, the second segment of every key")
    instance: str = Field("0", description="instance name of this process (several may run)")
    log_level: str = Field("INFO", description="logging level")
    status_period_s: float = Field(5.0, gt=0, description="seconds between one-line rate logs")


def load(cls: type[BaseSettings], config: str | None = None, **overrides: Any) -> BaseSettings:
    """Build settings of ``cls``: overrides > environment > YAML file (``config`` or CABBAGE_CONFIG)."""
    if config is not None:
        _read_yaml(config)  # fail early with a clear message
        old = os.environ.get("CABBAGE_CONFIG")
        os.environ["CABBAGE_CONFIG"] = str(config)
        try:
            return cls(**overrides)
        finally:
            if old is None:
                os.environ.pop("CABBAGE_CONFIG", None)
            else:
                os.environ["CABBAGE_CONFIG"] = old
    return cls(**overrides)


def describe(cls: type[BaseSettings]) -> str:
    """One line per setting: environment variable, default, description (for ``--help``)."""
    lines = []
    for name, f in cls.model_fields.items():
        default = f.default_factory() if f.default_factory is not None else f.default
        lines.append(f"  CABBAGE_{name.upper():<28} {name}: {f.description or ''} [default: {default!r}]")
    return "\n".join(lines)
