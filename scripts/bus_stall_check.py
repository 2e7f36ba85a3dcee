"""Do large messages arrive intact, and at all, when a process stalls? A check of the bus under load, with
``common.bus.BusConfig``'s sessions and Zenoh's shared-memory transport on and off (BusConfig keeps it off).

A router here and two spawned processes joined through it, as on a mesh:
- **put**: a publisher sends 20-400 KB samples (reliable, BLOCK), each prefixed with the SHA-256 of the rest,
  to a subscriber that checks them;
- **query**: clients here ask a queryable there for the SHA-256 of 4-200 KB payloads, ``--threads`` at once.
Every ``--every-ms`` one of the two processes is stopped (SIGSTOP) for ``--stall-ms``, the publisher and the
subscriber in turn: what a loaded 2-core machine does to a service now and then. Counts what arrived right,
changed on the way (wrong) or not at all (sent minus received; queries: missing).

    python scripts/bus_stall_check.py --seconds 25                  # short stalls: shared memory's corruption
    python scripts/bus_stall_check.py --seconds 30 --stall-ms 7000 --every-ms 2000   # stalls past 5 s
    python scripts/bus_stall_check.py --seconds 30 --stall-ms 7000 --every-ms 2000 \
        --set transport/link/tx/queue/congestion_control/block/wait_before_close=5000000   # Zenoh's 5 s
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.bus import BusConfig, free_tcp_endpoint

KEY = "check/stall"


def _config(
    mode: str,
    shm: bool,
    listen: str | None = None,
    connect: str | None = None,
    settings: dict[str, Any] | None = None,
) -> zenoh.Config:
    """BusConfig's session, with Zenoh's shared memory on or off and ``--set``'s settings on top."""
    bus = BusConfig(mode=mode, listen=(listen,) if listen else (), connect=(connect,) if connect else ())
    conf = bus.to_zenoh()
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
    for key, value in (settings or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _subscriber(endpoint: str, shm: bool, settings: dict[str, Any], ready: Any, counts_out: Any) -> None:
    session = zenoh.open(_config("client", shm, connect=endpoint, settings=settings))
    counts = {"right": 0, "wrong": 0}

    def check(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        counts["right" if hashlib.sha256(data[32:]).digest() == data[:32] else "wrong"] += 1

    session.declare_subscriber(f"{KEY}/put", check)
    session.declare_queryable(f"{KEY}/query", _answer_with_hash)
    ready.set()
    while True:
        time.sleep(0.25)
        counts_out.put(dict(counts))


def _answer_with_hash(query: zenoh.Query) -> None:
    data = query.payload.to_bytes() if query.payload is not None else b""
    query.reply(query.key_expr, hashlib.sha256(data).hexdigest().encode())


def _publisher(endpoint: str, shm: bool, settings: dict[str, Any], ready: Any, sent_out: Any) -> None:
    session = zenoh.open(_config("client", shm, connect=endpoint, settings=settings))
    publisher = session.declare_publisher(
        f"{KEY}/put", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )
    ready.set()
    time.sleep(1.0)  # the subscriber's route settles
    sent = 0
    while True:
        body = os.urandom(20_000 + (sent * 104_729) % 380_000)
        publisher.put(hashlib.sha256(body).digest() + body)
        sent += 1
        if sent % 20 == 0:
            sent_out.put(sent)


def _latest(q: Any, default: Any) -> Any:
    value = default
    while True:
        try:
            value = q.get_nowait()
        except queue.Empty:
            return value


def run(shm: bool, args: argparse.Namespace) -> dict[str, Any]:
    endpoint = free_tcp_endpoint()
    router = zenoh.open(_config("router", shm, listen=endpoint, settings=args.set))
    spawn = mp.get_context("spawn")
    sub_ready, pub_ready, counts_q, sent_q = spawn.Event(), spawn.Event(), spawn.Queue(), spawn.Queue()
    sub = spawn.Process(target=_subscriber, args=(endpoint, shm, args.set, sub_ready, counts_q), daemon=True)
    sub.start()
    if not sub_ready.wait(30):
        raise RuntimeError("the subscriber did not start")
    pub = spawn.Process(target=_publisher, args=(endpoint, shm, args.set, pub_ready, sent_q), daemon=True)
    pub.start()
    if not pub_ready.wait(30):
        raise RuntimeError("the publisher did not start")
    assert sub.pid is not None and pub.pid is not None
    client = zenoh.open(_config("client", shm, connect=endpoint, settings=args.set))
    time.sleep(1.5)
    queries = {"right": 0, "wrong": 0, "missing": 0}
    lock = threading.Lock()
    end = time.monotonic() + args.seconds

    def query_loop(seed: int) -> None:
        i = 0
        while time.monotonic() < end:
            data = os.urandom(4_000 + (seed * 7_919 + i * 104_729) % 196_000)
            i += 1
            got = [
                r.ok.payload.to_bytes().decode()
                for r in client.get(f"{KEY}/query", payload=data, timeout=5.0)
                if r.ok
            ]
            outcome = (
                "missing" if not got else "right" if got[0] == hashlib.sha256(data).hexdigest() else "wrong"
            )
            with lock:
                queries[outcome] += 1

    threads = [threading.Thread(target=query_loop, args=(k,)) for k in range(args.threads)]
    for t in threads:
        t.start()
    stalls = 0
    while time.monotonic() < end:
        time.sleep(args.every_ms / 1000)
        victim = (sub.pid, pub.pid)[stalls % 2]
        os.kill(victim, signal.SIGSTOP)
        time.sleep(args.stall_ms / 1000)
        os.kill(victim, signal.SIGCONT)
        stalls += 1
    for t in threads:
        t.join()
    os.kill(pub.pid, signal.SIGSTOP)  # no more puts: what was sent is what the subscriber should have
    sent = _latest(sent_q, 0)
    time.sleep(2.0)
    puts = _latest(counts_q, {"right": 0, "wrong": 0})
    for process in (pub, sub):
        process.kill()
    client.close()
    router.close()
    lost = max(0, sent - puts["right"] - puts["wrong"])  # a lower bound: up to 19 sends are not yet reported
    return {"stalls": stalls, "put": {**puts, "sent (to the last 20)": sent, "lost": lost}, "query": queries}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=25.0, help="per setting")
    parser.add_argument("--threads", type=int, default=4, help="queries in flight")
    parser.add_argument("--stall-ms", type=float, default=300.0)
    parser.add_argument("--every-ms", type=float, default=200.0, help="running time between two stalls")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="a Zenoh setting for every session, e.g. transport/link/tx/queue/congestion_control/block/"
        "wait_before_close=60000000",
    )
    parser.add_argument("--shm", choices=["both", "on", "off"], default="both")
    args = parser.parse_args()
    try:
        args.set = {key: json.loads(value) for key, value in (item.split("=", 1) for item in args.set)}
    except ValueError:
        parser.error("--set takes KEY=JSON")
    for shm in {"both": (True, False), "on": (True,), "off": (False,)}[args.shm]:
        print(f"shared memory {'on ' if shm else 'off'}: {json.dumps(run(shm, args))}", flush=True)


if __name__ == "__main__":
    main()
