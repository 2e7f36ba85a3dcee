from __future__ import annotations

import argparse
import json

import pytest

from common.bus import BLOCK_WAIT_BEFORE_CLOSE_US, WAIT_BEFORE_CLOSE, BusConfig, add_bus_args, bus_config_from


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


def test_shared_memory_is_off_even_where_a_config_file_turns_it_on(tmp_path) -> None:
    """Zenoh's shared memory corrupts payloads when a process stalls (scripts/bus_stall_check.py)."""
    assert json.loads(parse([], {}).to_zenoh().get_json("transport/shared_memory/enabled")) is False
    path = tmp_path / "z.json5"
    path.write_text("{ transport: { shared_memory: { enabled: true } } }")
    conf = parse([], {"FLO_ZENOH_CONFIG": str(path)}).to_zenoh()
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


def test_a_blocked_link_waits_a_minute_before_closing_unless_the_config_file_says_otherwise(tmp_path) -> None:
    assert json.loads(parse([], {}).to_zenoh().get_json(WAIT_BEFORE_CLOSE)) == BLOCK_WAIT_BEFORE_CLOSE_US
    path = tmp_path / "z.json5"
    path.write_text(
        "{ transport: { link: { tx: { queue: { congestion_control: { block: { wait_before_close: 9000000 } } } } } } }"
    )
    conf = parse([], {"FLO_ZENOH_CONFIG": str(path)}).to_zenoh()
    assert json.loads(conf.get_json(WAIT_BEFORE_CLOSE)) == 9_000_000


def _stall_check(monkeypatch: pytest.MonkeyPatch, **settings: float) -> dict:
    import importlib
    from pathlib import Path

    # Importable by name: the check's spawned processes import it again.
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    check = importlib.import_module("bus_stall_check")
    return check.run(False, argparse.Namespace(**{"threads": 2, "set": {}, **settings}))


@pytest.mark.slow
def test_large_samples_arrive_intact_while_processes_stall(monkeypatch: pytest.MonkeyPatch) -> None:
    """Through a router, 20-400 KB samples and queries while the publisher and subscriber are stopped for
    300 ms in turn. With Zenoh's shared memory on, this corrupted about 1 % of the samples."""
    result = _stall_check(monkeypatch, seconds=10.0, stall_ms=300.0, every_ms=200.0)
    assert result["stalls"] >= 10
    assert result["put"]["right"] > 100 and result["put"]["wrong"] == 0 and result["put"]["lost"] == 0
    assert result["query"]["right"] > 50 and result["query"]["wrong"] == 0 and result["query"]["missing"] == 0


def test_nothing_sent_with_back_pressure_is_lost_while_a_receiver_stalls_for_seconds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Stopped for 6 s at a time, past Zenoh's 5 s before a blocked link closes: with that default, a
    subscriber stalled 7 s at a time lost more than half of the samples sent to it."""
    result = _stall_check(monkeypatch, seconds=8.0, stall_ms=6000.0, every_ms=1000.0)
    assert result["stalls"] >= 1
    assert result["put"]["right"] > 50 and result["put"]["wrong"] == 0 and result["put"]["lost"] == 0
