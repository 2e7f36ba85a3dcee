"""One way to open a Zenoh session, and the embedded router.

Settings come, lowest precedence first, from a JSON5 Zenoh config file, then environment variables
(``FLO_ZENOH_CONFIG``, ``FLO_ZENOH_MODE``, ``FLO_ZENOH_CONNECT``, ``FLO_ZENOH_LISTEN``, ``FLO_PREFIX``), then the
command-line flags every entry point shares (``--config``, ``--mode``, ``--connect``, ``--listen``,
``--prefix``). Multicast scouting is off unless asked for: sessions find each other through explicit
endpoints, so tests on one machine never see another run's services.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import zenoh

from common.keys import DEFAULT_PREFIX, Keys

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus."""

    mode: str | None = None
    """Zenoh mode: ``client`` (through a router), ``peer`` or ``router``; unset: the config file's, else client."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to; a client with none connects to the local router, ``tcp/127.0.0.1:7447``."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on (routers and peers)."""
    config_file: str | None = None
    """A Zenoh JSON5 config file applied before the settings above."""
    multicast: bool = False
    """Multicast scouting; off so that only explicit endpoints are used."""
    prefix: str = DEFAULT_PREFIX
    """Key prefix shared by every service of one deployment."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"invalid bus mode {self.mode!r}; expected one of {MODES}")
        Keys(self.prefix)  # validates

    @property
    def keys(self) -> Keys:
        return Keys(self.prefix)

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        mode = self.mode or (json.loads(conf.get_json("mode")) if self.config_file else "client")
        conf.insert_json5("mode", json.dumps(mode))
        file_connect = json.loads(conf.get_json("connect/endpoints")) if self.config_file else []
        connect = list(self.connect) or ([] if file_connect else [DEFAULT_ROUTER] if mode == "client" else [])
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        return conf

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> BusConfig:
        return cls(**{**values, "connect": tuple(values["connect"]), "listen": tuple(values["listen"])})


def _split(value: str | None) -> tuple[str, ...]:
    return tuple(e.strip() for e in value.split(",") if e.strip()) if value else ()


def add_bus_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bus (also FLO_ZENOH_* environment variables)")
    group.add_argument("--mode", choices=MODES, help="Zenoh mode (env FLO_ZENOH_MODE; default client)")
    group.add_argument("--connect", help="comma-separated endpoints to connect to (env FLO_ZENOH_CONNECT)")
    group.add_argument("--listen", help="comma-separated endpoints to listen on (env FLO_ZENOH_LISTEN)")
    group.add_argument("--config", dest="zenoh_config", help="Zenoh JSON5 config file (env FLO_ZENOH_CONFIG)")
    group.add_argument("--prefix", help=f"key prefix (env FLO_PREFIX; default {DEFAULT_PREFIX})")
    group.add_argument("--multicast", action="store_true", default=None, help="enable multicast scouting")


def bus_config_from(
    args: argparse.Namespace | None = None, env: Mapping[str, str] | None = None
) -> BusConfig:
    """Resolve the bus settings: flags over environment over defaults (the JSON5 file is applied first)."""
    env = os.environ if env is None else env
    flags = vars(args) if args is not None else {}

    def pick(flag: str, var: str) -> Any:
        value = flags.get(flag)
        return value if value is not None else env.get(var)

    values: dict[str, Any] = {}
    if mode := pick("mode", "FLO_ZENOH_MODE"):
        values["mode"] = mode
    if connect := pick("connect", "FLO_ZENOH_CONNECT"):
        values["connect"] = _split(connect)
    if listen := pick("listen", "FLO_ZENOH_LISTEN"):
        values["listen"] = _split(listen)
    if config_file := pick("zenoh_config", "FLO_ZENOH_CONFIG"):
        values["config_file"] = config_file
    if prefix := pick("prefix", "FLO_PREFIX"):
        values["prefix"] = prefix
    if flags.get("multicast"):
        values["multicast"] = True
    return BusConfig(**values)


def open_session(config: BusConfig) -> zenoh.Session:
    return zenoh.open(config.to_zenoh())


@dataclass
class EmbeddedRouter:
    """A Python Zenoh session in router mode, so a single-machine run needs no separate ``zenohd``.

    Use as a context manager; ``endpoints`` are what clients connect to."""

    listen: tuple[str, ...] = (DEFAULT_ROUTER,)
    prefix: str = DEFAULT_PREFIX
    session: zenoh.Session | None = field(default=None, init=False)

    @property
    def config(self) -> BusConfig:
        return BusConfig(mode="router", listen=self.listen, prefix=self.prefix)

    def client_config(self) -> BusConfig:
        return BusConfig(mode="client", connect=self.listen, prefix=self.prefix)

    def __enter__(self) -> EmbeddedRouter:
        self.session = open_session(self.config)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


def free_tcp_endpoint() -> str:
    """A loopback endpoint on a port that is free now (for tests and parallel local runs)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"
