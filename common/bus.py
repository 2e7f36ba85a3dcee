"""One way to open a Zenoh session, and the embedded router.

Settings come, lowest precedence first, from a JSON5 Zenoh config file, then environment variables
(``FLO_ZENOH_CONFIG``, ``FLO_ZENOH_MODE``, ``FLO_ZENOH_CONNECT``, ``FLO_ZENOH_LISTEN``, ``FLO_PREFIX``), then the
command-line flags every entry point shares (``--config``, ``--mode``, ``--connect``, ``--listen``,
``--prefix``). Multicast scouting is off unless asked for: sessions find each other through explicit
endpoints, so tests on one machine never see another run's services.

Two of Zenoh's defaults lose data on a loaded machine, so every session changes them
(``scripts/bus_stall_check.py`` measures both):
- a reliable (BLOCK) message that waits 5 s for queue space closes the link, and everything queued on it is
  lost; a receiver busy for a few seconds is enough. flo waits ``BLOCK_WAIT_BEFORE_CLOSE_US`` (15 s) instead,
  unless the config file sets its own value. Not longer: a peer cut off the network holds a router's BLOCK
  traffic to it for that long, and its lease does not end that wait (with 60 s a cut link left a learner
  unanswering for 36 s, tests/common/test_multihost.py);
- the shared-memory transport hands receivers corrupted payloads when a process stalls: it is always off
  (loopback TCP copies instead).

``--secure DIR`` (``FLO_SECURE``; a directory made by ``flo certs``, :mod:`common.security`) puts every link
on TLS with the lab's CA and logs in with a user and password: a router listening on ``tls/...`` with the
router certificate and the users' dictionary, every other session as ``--user`` (``FLO_USER``; a service's
default is its own name, anything else's ``operator``). Endpoints must then be ``tls/HOST:PORT`` with a
HOST the router certificate names.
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
DEFAULT_SECURE_ROUTER = "tls/localhost:7447"
MODES = ("peer", "client", "router")
WAIT_BEFORE_CLOSE = "transport/link/tx/queue/congestion_control/block/wait_before_close"
BLOCK_WAIT_BEFORE_CLOSE_US = 15_000_000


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
    secure: str | None = None
    """A ``flo certs`` directory: TLS and user/password authentication on every link."""
    user: str | None = None
    """Who this session logs in as when ``secure`` (default ``operator``)."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"invalid bus mode {self.mode!r}; expected one of {MODES}")
        Keys(self.prefix)  # validates
        if self.secure is not None:
            plain = [e for e in (*self.connect, *self.listen) if not e.startswith("tls/")]
            if plain:
                raise ValueError(f"a secure bus takes tls/HOST:PORT endpoints only, not {plain}")

    @property
    def keys(self) -> Keys:
        return Keys(self.prefix)

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        mode = self.mode or (json.loads(conf.get_json("mode")) if self.config_file else "client")
        conf.insert_json5("mode", json.dumps(mode))
        file_connect = json.loads(conf.get_json("connect/endpoints")) if self.config_file else []
        default = DEFAULT_SECURE_ROUTER if self.secure else DEFAULT_ROUTER
        connect = list(self.connect) or ([] if file_connect else [default] if mode == "client" else [])
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        # With 5 s (Zenoh's), a receiver stalled 7 s at a time lost 2,143 of 3,660 BLOCK samples; with 15 s or 60 s, none.
        if conf.get_json(WAIT_BEFORE_CLOSE) == _ZENOH_DEFAULTS.get_json(WAIT_BEFORE_CLOSE):
            conf.insert_json5(WAIT_BEFORE_CLOSE, json.dumps(BLOCK_WAIT_BEFORE_CLOSE_US))
        # Shared memory corrupted 7-21 of ~6,400 samples under 300 ms stalls (0 with it off), whatever the wait.
        conf.insert_json5("transport/shared_memory/enabled", "false")
        if self.secure:
            self._secure(conf, connect)
        return conf

    def _secure(self, conf: zenoh.Config, connect: list[str]) -> None:
        from common.security import access_control, password_of, require

        base = require(self.secure or "", "ca.crt")
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(base / "ca.crt")))
        if self.listen:  # accepting links: the router's certificate and the users it lets in
            require(base, "router.key", "router.crt", "users.txt")
            conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(base / "router.key")))
            conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(base / "router.crt")))
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(base / "users.txt")))
            conf.insert_json5("access_control", json.dumps(access_control(self.prefix)))
        if connect or not self.listen:
            user = self.user or "operator"
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password_of(base, user)))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> BusConfig:
        return cls(**{**values, "connect": tuple(values["connect"]), "listen": tuple(values["listen"])})


_ZENOH_DEFAULTS = zenoh.Config()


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
    group.add_argument(
        "--secure", metavar="DIR", help="TLS and log-in with the `flo certs` directory DIR (env FLO_SECURE)"
    )
    group.add_argument("--user", help="who to log in as on a secure bus (env FLO_USER; default operator)")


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
    if secure := pick("secure", "FLO_SECURE"):
        values["secure"] = secure
    if user := pick("user", "FLO_USER"):
        values["user"] = user
    return BusConfig(**values)


def open_session(config: BusConfig) -> zenoh.Session:
    return zenoh.open(config.to_zenoh())


@dataclass
class EmbeddedRouter:
    """A Python Zenoh session in router mode, so a single-machine run needs no separate ``zenohd``.

    Use as a context manager; ``endpoints`` are what clients connect to."""

    listen: tuple[str, ...] = (DEFAULT_ROUTER,)
    prefix: str = DEFAULT_PREFIX
    secure: str | None = None
    session: zenoh.Session | None = field(default=None, init=False)

    @property
    def config(self) -> BusConfig:
        return BusConfig(mode="router", listen=self.listen, prefix=self.prefix, secure=self.secure)

    def client_config(self, user: str | None = None) -> BusConfig:
        return BusConfig(
            mode="client", connect=self.listen, prefix=self.prefix, secure=self.secure, user=user
        )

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
