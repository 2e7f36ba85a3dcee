"""Entry points: ``python -m services.<name>`` parses the shared bus flags and one ``--flag`` per field of the
service's config dataclass, then serves until SIGINT/SIGTERM. Nothing here knows a particular service."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import threading
from typing import Any

from common.bus import BusConfig, add_bus_args, bus_config_from, open_session
from common.runtime import Service


def add_config_args(parser: argparse.ArgumentParser, config_cls: type) -> None:
    """One ``--flag`` per field of a service's config dataclass (help from the field's metadata)."""
    if not dataclasses.is_dataclass(config_cls):
        return
    group = parser.add_argument_group(f"{config_cls.__name__} options")
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else None
        help_text = f.metadata.get("help", "")
        if isinstance(default, bool):
            group.add_argument(
                flag,
                dest=f"cfg_{f.name}",
                action=argparse.BooleanOptionalAction,
                default=None,
                help=help_text,
            )
        else:
            kind = type(default) if default is not None else str
            group.add_argument(
                flag, dest=f"cfg_{f.name}", type=kind, default=None, help=f"{help_text} (default {default})"
            )


def config_from_args(config_cls: type, args: argparse.Namespace) -> Any:
    if not dataclasses.is_dataclass(config_cls):
        return None
    values = {f.name: getattr(args, f"cfg_{f.name}") for f in dataclasses.fields(config_cls)}
    return config_cls(**{k: v for k, v in values.items() if v is not None})


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM (what ``docker stop`` sends) only set the stop event."""

    def handle(signum: int, _frame: object) -> None:
        logging.getLogger("flo").info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handle)
    signal.signal(signal.SIGTERM, handle)


def run_service(
    service_cls: type[Service[Any]],
    bus: BusConfig,
    config: Any,
    stop: threading.Event,
    instance: str | None = None,
) -> None:
    """Open the service's sessions (one for requests, one for streams), run it until ``stop``, close them."""
    if bus.secure and bus.user is None:
        bus = dataclasses.replace(bus, user=service_cls.name)  # a service logs in as itself
    with open_session(bus) as session, open_session(bus) as streams:
        service_cls(session, config, stop, bus=bus, instance=instance, stream_session=streams).run()


def service_main(service_cls: type[Service[Any]], argv: list[str] | None = None) -> int:
    """``python -m services.<name>``: parse the shared bus flags and the service's config, serve until signalled."""
    parser = argparse.ArgumentParser(
        prog=f"python -m services.{service_cls.name}",
        description=(service_cls.__doc__ or "").strip().split("\n")[0],
    )
    add_bus_args(parser)
    parser.add_argument("--instance", help="instance id (default: random; env FLO_INSTANCE)")
    parser.add_argument("--log-level", default=os.environ.get("FLO_LOG_LEVEL", "INFO"))
    add_config_args(parser, service_cls.Config)
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    try:
        bus = bus_config_from(args)
        config = config_from_args(service_cls.Config, args)
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))
    stop = threading.Event()
    install_signal_handlers(stop)
    run_service(service_cls, bus, config, stop, instance=args.instance)
    return 0


def configure_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
