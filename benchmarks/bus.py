"""Bus throughput and query latency against an in-process queue doing the same transfer, in the same run.

Images: 64x64x3 uint8, msgpack-encoded, publisher -> embedded router -> subscriber, BLOCK congestion control.
Queries: a small request and reply through the router, p50/p99 round trip.
Queries under load: a service's ``info`` round trip while a rollout stream saturates that service (its
sample handler is slower than the stream, so the sample inbox stays full and back-pressure holds the
publisher), against the same service idle. Service, publisher and client are separate processes.
"""

from __future__ import annotations

import multiprocessing
import queue
import threading
import time
from typing import Any

import numpy as np
import zenoh

from common import codec
from common.bus import BusConfig, EmbeddedRouter, free_tcp_endpoint, open_session
from common.client import AliveWatcher, request
from common.entry import install_signal_handlers, run_service
from common.keys import QUERY_PRIORITY, RELIABLE_BULK
from common.records import ChunkBuilder, RolloutChunk
from common.runtime import SAMPLE_INBOX, Service

IMAGES = 20_000
QUERIES = 2_000
LOAD_ROUNDS = 8  # idle and loaded windows alternate, so the VM's drift from second to second hits both alike
LOAD_QUERIES = 60  # per window
CHUNK_STEPS = 32  # the actors' default: one navigation episode, ~400 KB
SAMPLE_WORK_S = (
    0.001  # a consumer's work per chunk beside decoding it: slower than the stream, so it saturates
)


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
    return BusConfig(mode="client", connect=(endpoint,)).to_zenoh()


class SaturatedSink(Service[None]):
    """Consumes every actor's rollouts, more slowly than they come, as a busy learner would."""

    name = "sink"

    def setup(self) -> None:
        self.subscribe(self.keys.rollouts(), self.on_chunk)
        self.chunks = 0

    def on_chunk(self, message: dict[str, Any], _key: str) -> None:
        RolloutChunk.from_wire(message)
        self.chunks += 1
        time.sleep(SAMPLE_WORK_S)

    def summary(self) -> dict[str, Any]:
        return {"chunks": self.chunks, "waiting": self._samples.qsize()}


def _sink_main(endpoint: str) -> None:
    stop = threading.Event()
    install_signal_handlers(stop)
    run_service(SaturatedSink, BusConfig(mode="client", connect=(endpoint,)), None, stop, "bench")


def _stream_main(endpoint: str, go: Any) -> None:
    """Publish rollout chunks (random 64x64 images) as fast as back-pressure lets it while ``go`` is set, until
    terminated. One chunk is encoded once and sent again and again, so the publisher's own CPU stays off the
    two cores."""
    rng = np.random.default_rng(1)
    builder = ChunkBuilder("bench-actor", "nav", CHUNK_STEPS)
    row = {
        "episode": 0,
        "image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "obs": np.zeros(0, np.float32),
        "action": np.int64(0),
        "state": np.zeros(9, np.float32),
        "terminated": False,
        "truncated": False,
        "policy_version": 0,
    }
    with open_session(BusConfig(mode="client", connect=(endpoint,))) as session:
        pub = session.declare_publisher(
            BusConfig().keys.rollouts("bench-actor"),
            congestion_control=RELIABLE_BULK.congestion,
            priority=RELIABLE_BULK.priority,
        )
        for step in range(CHUNK_STEPS):
            builder.add({}, step=step, **row)
        payload = builder.encode(0)
        while True:
            go.wait()
            pub.put(payload)


def _info_latencies(session: zenoh.Session, key: str, count: int) -> np.ndarray:
    lat = np.empty(count)
    for i in range(count):
        start = time.perf_counter()
        request(session, key)
        lat[i] = time.perf_counter() - start
        time.sleep(0.005)  # spread the queries over the stream instead of a burst
    return lat


def queries_under_load(endpoint: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(idle latencies, loaded latencies, chunks/s the sink consumed while loaded)."""
    ctx = multiprocessing.get_context("spawn")
    go = ctx.Event()
    sink = ctx.Process(target=_sink_main, args=(endpoint,), daemon=True)
    stream = ctx.Process(target=_stream_main, args=(endpoint, go), daemon=True)
    sink.start()
    stream.start()
    idle, loaded, rates = [], [], []
    try:
        with zenoh.open(_client(endpoint)) as session:
            watcher = AliveWatcher(session, BusConfig().keys)
            assert watcher.wait_for(["sink"], timeout=60), "the sink service did not come alive"
            watcher.close()
            key = BusConfig().keys.info("sink", "bench")
            _info_latencies(session, key, 50)  # warm-up
            for _ in range(LOAD_ROUNDS):
                while request(session, key)["config"]["waiting"]:  # idle: the stream paused and drained
                    time.sleep(0.05)
                idle.append(_info_latencies(session, key, LOAD_QUERIES))
                go.set()
                deadline = time.monotonic() + 10
                while request(session, key)["config"]["waiting"] < SAMPLE_INBOX - 8:  # saturated
                    assert time.monotonic() < deadline, "the stream did not saturate the sink"
                    time.sleep(0.05)
                before = request(session, key)["config"]["chunks"]
                started = time.perf_counter()
                loaded.append(_info_latencies(session, key, LOAD_QUERIES))
                after = request(session, key)["config"]
                go.clear()
                assert after["waiting"] > SAMPLE_INBOX // 2, f"the sink was not saturated throughout: {after}"
                rates.append((after["chunks"] - before) / (time.perf_counter() - started))
    finally:
        for proc in (stream, sink):
            proc.terminate()
            proc.join(10)
    return np.concatenate(idle), np.concatenate(loaded), float(np.median(rates))


def run() -> None:
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    mb = image.nbytes / 1e6
    endpoint = free_tcp_endpoint()
    with EmbeddedRouter(listen=(endpoint,)):
        q_rate = queue_images(image)
        b_rate = bus_images(endpoint, image)
        q_lat = queue_queries() * 1e3
        b_lat = bus_queries(endpoint) * 1e3
        idle, loaded, rate = queries_under_load(endpoint)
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
    i50, i99 = np.percentile(idle * 1e3, [50, 99])
    l50, l99 = np.percentile(loaded * 1e3, [50, 99])
    print(f"service info query, service idle:           p50 {i50:.3f} ms p99 {i99:.3f} ms")
    print(
        f"service info query, rollouts saturating it: p50 {l50:.3f} ms p99 {l99:.3f} ms  "
        f"ratio p99 {l99 / i99:.2f}x   goal <= 3x  ({rate:.0f} chunks/s of {CHUNK_STEPS} steps consumed)"
    )


if __name__ == "__main__":
    run()
