"""Do large queries survive a receiver that stalls? A check of the bus under the failure class of Zenoh's
shared-memory transport (eclipse-zenoh/zenoh#2628: a chunk whose receiver is descheduled for over ~100 ms is
invalidated, and the query is dropped).

A router here, a queryable in a spawned process that answers each query with the SHA-256 of its payload, and
``--threads`` clients querying it back to back with payloads of 4 KB to 200 KB, while the queryable process is
stopped (SIGSTOP) for ``--stall-ms`` every ``--every-ms``. Counts the replies that are right, wrong (a payload
that changed on the way) and missing, with Zenoh's shared memory on and then off.

    python scripts/bus_stall_check.py --seconds 25
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.bus import free_tcp_endpoint


def _config(mode: str, shm: bool, listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
    return conf


def _hasher(endpoint: str, shm: bool, ready: Any) -> None:
    session = zenoh.open(_config("client", shm, connect=endpoint))

    def answer(query: zenoh.Query) -> None:
        data = query.payload.to_bytes() if query.payload is not None else b""
        query.reply(query.key_expr, hashlib.sha256(data).hexdigest().encode())

    session.declare_queryable("check/hash", answer)
    ready.set()
    while True:
        time.sleep(1)


def run(shm: bool, args: argparse.Namespace) -> dict[str, int]:
    endpoint = free_tcp_endpoint()
    router = zenoh.open(_config("router", shm, listen=endpoint))
    ready = mp.get_context("spawn").Event()
    hasher = mp.get_context("spawn").Process(target=_hasher, args=(endpoint, shm, ready), daemon=True)
    hasher.start()
    if not ready.wait(30):
        raise RuntimeError("the queryable did not start")
    client = zenoh.open(_config("client", shm, connect=endpoint))
    time.sleep(1.0)  # routes settle
    counts = {"right": 0, "wrong": 0, "missing": 0}
    lock = threading.Lock()
    end = time.monotonic() + args.seconds

    def query_loop(seed: int) -> None:
        i = 0
        while time.monotonic() < end:
            data = os.urandom(4_000 + (seed * 7_919 + i * 104_729) % 196_000)
            i += 1
            replies = [
                r.ok.payload.to_bytes().decode()
                for r in client.get("check/hash", payload=data, timeout=5.0)
                if r.ok
            ]
            outcome = (
                "missing"
                if not replies
                else "right"
                if replies[0] == hashlib.sha256(data).hexdigest()
                else "wrong"
            )
            with lock:
                counts[outcome] += 1

    threads = [threading.Thread(target=query_loop, args=(k,)) for k in range(args.threads)]
    for t in threads:
        t.start()
    while time.monotonic() < end:
        time.sleep(args.every_ms / 1000)
        os.kill(hasher.pid, signal.SIGSTOP)
        time.sleep(args.stall_ms / 1000)
        os.kill(hasher.pid, signal.SIGCONT)
    for t in threads:
        t.join()
    hasher.kill()
    client.close()
    router.close()
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=25.0, help="per setting")
    parser.add_argument("--threads", type=int, default=8, help="queries in flight")
    parser.add_argument("--stall-ms", type=float, default=250.0)
    parser.add_argument("--every-ms", type=float, default=200.0, help="running time between two stalls")
    args = parser.parse_args()
    for shm in (True, False):
        counts = run(shm, args)
        print(f"shared memory {'on ' if shm else 'off'}: {counts}", flush=True)


if __name__ == "__main__":
    main()
