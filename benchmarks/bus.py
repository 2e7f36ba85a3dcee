"""Bus throughput and query latency against an in-process queue doing the same transfer, in the same run.

Images: 64x64x3 uint8, msgpack-encoded, publisher -> embedded router -> subscriber, BLOCK congestion control.
Queries: a small request and reply through the router, p50/p99 round trip.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import zenoh

from common import codec
from common.bus import EmbeddedRouter, free_tcp_endpoint
from common.keys import QUERY_PRIORITY, RELIABLE_BULK

IMAGES = 20_000
QUERIES = 2_000


def _image_message(seq: int, image: np.ndarray) -> bytes:
    return codec.encode({"seq": seq, "image": image})


def queue_images(image: np.ndarray) -> float:
    q: queue.Queue[bytes] = queue.Queue(64)

    def consume() -> None:
        for _ in range(IMAGES):
            codec.decode(q.get())

    t = threading.Thread(target=consume)
    start = time.perf_counter()
    t.start()
    for seq in range(IMAGES):
        q.put(_image_message(seq, image))
    t.join()
    return IMAGES / (time.perf_counter() - start)


def bus_images(endpoint: str, image: np.ndarray) -> float:
    conf = _client(endpoint)
    with zenoh.open(conf) as sub_s, zenoh.open(conf) as pub_s:
        sub = sub_s.declare_subscriber("bench/images", zenoh.handlers.FifoChannel(64))
        time.sleep(0.5)
        done = threading.Event()
        count = [0]

        def consume() -> None:
            while count[0] < IMAGES:
                sample = sub.recv()
                assert sample is not None
                codec.decode(sample.payload.to_bytes())
                count[0] += 1
            done.set()

        t = threading.Thread(target=consume, daemon=True)
        pub = pub_s.declare_publisher(
            "bench/images", congestion_control=RELIABLE_BULK.congestion, priority=RELIABLE_BULK.priority
        )
        start = time.perf_counter()
        t.start()
        for seq in range(IMAGES):
            pub.put(_image_message(seq, image))
        done.wait(120)
        rate = count[0] / (time.perf_counter() - start)
        pub.undeclare()
        sub.undeclare()
    return rate


def queue_queries() -> np.ndarray:
    requests: queue.Queue[bytes] = queue.Queue()
    replies: queue.Queue[bytes] = queue.Queue()

    def serve() -> None:
        for _ in range(QUERIES):
            req = codec.decode(requests.get())
            replies.put(codec.encode({"ok": True, "echo": req["x"]}))

    t = threading.Thread(target=serve)
    t.start()
    lat = np.empty(QUERIES)
    for i in range(QUERIES):
        start = time.perf_counter()
        requests.put(codec.encode({"x": i}))
        codec.decode(replies.get())
        lat[i] = time.perf_counter() - start
    t.join()
    return lat


def bus_queries(endpoint: str) -> np.ndarray:
    conf = _client(endpoint)
    with zenoh.open(conf) as server_s, zenoh.open(conf) as client_s:
        inbox: queue.Queue[zenoh.Query] = queue.Queue()
        qable = server_s.declare_queryable("bench/echo", inbox.put)
        stop = threading.Event()

        def serve() -> None:  # as the service runtime does: the callback enqueues, a loop replies
            while not stop.is_set():
                try:
                    query = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                req = codec.decode(query.payload.to_bytes() if query.payload else b"")
                query.reply(query.key_expr, codec.encode({"ok": True, "echo": req["x"]}))
                query.drop()

        t = threading.Thread(target=serve)
        t.start()
        time.sleep(0.5)
        lat = np.empty(QUERIES)
        for i in range(QUERIES):
            start = time.perf_counter()
            for reply in client_s.get("bench/echo", payload=codec.encode({"x": i}), priority=QUERY_PRIORITY):
                assert reply.ok is not None
                codec.decode(reply.ok.payload.to_bytes())
            lat[i] = time.perf_counter() - start
        stop.set()
        t.join()
        qable.undeclare()
    return lat


def _client(endpoint: str) -> zenoh.Config:
    from common.bus import BusConfig

    return BusConfig(mode="client", connect=(endpoint,)).to_zenoh()


def run() -> None:
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    mb = image.nbytes / 1e6
    endpoint = free_tcp_endpoint()
    with EmbeddedRouter(listen=(endpoint,)):
        q_rate = queue_images(image)
        b_rate = bus_images(endpoint, image)
        q_lat = queue_queries() * 1e3
        b_lat = bus_queries(endpoint) * 1e3
    print(f"images 64x64x3 in-process queue: {q_rate:9.0f} msg/s {q_rate * mb:7.1f} MB/s")
    print(
        f"images 64x64x3 pub->router->sub: {b_rate:9.0f} msg/s {b_rate * mb:7.1f} MB/s  ratio {b_rate / q_rate:.2f}"
    )
    q50, q99 = np.percentile(q_lat, [50, 99])
    b50, b99 = np.percentile(b_lat, [50, 99])
    print(f"query round trip in-process queue: p50 {q50:.3f} ms p99 {q99:.3f} ms")
    print(
        f"query round trip via router:       p50 {b50:.3f} ms p99 {b99:.3f} ms  "
        f"ratio p50 {b50 / q50:.1f}x p99 {b99 / q99:.1f}x"
    )


if __name__ == "__main__":
    run()
