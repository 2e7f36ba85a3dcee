"""BLOCK congestion control delivers everything to a deliberately slow subscriber (DROP would not)."""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from common import codec
from common.bus import BusConfig
from common.keys import RELIABLE_BULK

COUNT = 10_000


def test_block_publisher_delivers_every_image_to_a_slow_subscriber(bus: BusConfig) -> None:
    key = bus.keys.rollouts("test")
    received: list[int] = []
    with zenoh.open(bus.to_zenoh()) as sub_session, zenoh.open(bus.to_zenoh()) as pub_session:
        sub = sub_session.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
        time.sleep(0.5)  # let the subscription reach the router

        def consume() -> None:
            while len(received) < COUNT:
                sample = sub.recv()
                received.append(int(codec.decode(sample.payload.to_bytes())["seq"]))
                if len(received) % 4 == 0:
                    time.sleep(0.0005)  # slower than the publisher

        consumer = threading.Thread(target=consume, daemon=True)
        consumer.start()
        pub = pub_session.declare_publisher(
            key, congestion_control=RELIABLE_BULK.congestion, priority=RELIABLE_BULK.priority
        )
        image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
        for seq in range(COUNT):
            pub.put(codec.encode({"seq": seq, "image": image}))
        consumer.join(120)
        pub.undeclare()
        sub.undeclare()
    assert received == list(range(COUNT))
