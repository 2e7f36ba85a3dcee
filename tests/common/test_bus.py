from __future__ import annotations

import argparse
import json

import pytest

from common.bus import BusConfig, add_bus_args, bus_config_from


def parse(argv: list[str], env: dict[str, str]) -> BusConfig:
    parser = argparse.ArgumentParser()
    add_bus_args(parser)
    return bus_config_from(parser.parse_args(argv), env)


def test_defaults_are_a_client_of_the_local_router_without_multicast() -> None:
    cfg = parse([], {})
    assert cfg.mode is None and cfg.connect == () and not cfg.multicast
    assert json.loads(cfg.to_zenoh().get_json("mode")) == "client"
    z = json.loads(cfg.to_zenoh().get_json("connect/endpoints"))
    assert z == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.to_zenoh().get_json("scouting/multicast/enabled")) is False


def test_flags_override_environment() -> None:
    env = {"FLO_ZENOH_MODE": "peer", "FLO_ZENOH_CONNECT": "tcp/10.0.0.1:7447", "FLO_PREFIX": "lab"}
    cfg = parse([], env)
    assert (cfg.mode, cfg.connect, cfg.prefix) == ("peer", ("tcp/10.0.0.1:7447",), "lab")
    cfg = parse(["--mode", "client", "--connect", "tcp/a:1,tcp/b:2"], env)
    assert cfg.mode == "client" and cfg.connect == ("tcp/a:1", "tcp/b:2") and cfg.prefix == "lab"


def test_config_file_is_applied_first(tmp_path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", metadata: { name: "lab" }, listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    cfg = parse(["--listen", "tcp/127.0.0.1:7000"], {"FLO_ZENOH_CONFIG": str(path)})
    conf = cfg.to_zenoh()
    assert json.loads(conf.get_json("metadata"))["name"] == "lab"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(conf.get_json("mode")) == "peer"  # the file's mode, since no flag or variable set one


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="mode"):
        BusConfig(mode="server")
    with pytest.raises(ValueError, match="prefix"):
        BusConfig(prefix="flo/*")
