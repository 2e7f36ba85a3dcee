"""Every key expression of the system, under one configurable prefix (default ``flo``).

Delivery per published key (``docs/design-notes.md``, "Bus": DROP loses messages silently under load):

=========================  ===========  =====================  ==============================================
key                        congestion   priority               why
=========================  ===========  =====================  ==============================================
``rollouts/<actor>``       BLOCK        DATA_LOW               training data: a lost step corrupts episodes;
                                                               bulk, so it must not stall requests
``policy``                 BLOCK        DATA                   a missed weight version would leave an actor
                                                               on a stale policy
``transitions``            BLOCK        DATA_LOW               rewarded training data for the learner
``events/<service>``       DROP         DATA_HIGH              progress/telemetry: the next one supersedes
=========================  ===========  =====================  ==============================================

Queries (``<service>/<name>``) are request/reply on their own priority (INTERACTIVE_HIGH), so bulk streams
cannot queue ahead of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

DEFAULT_PREFIX = "flo"
SERVICES = ("classifier", "actors", "learner", "planner")


@dataclass(frozen=True)
class Delivery:
    congestion: zenoh.CongestionControl
    priority: zenoh.Priority


RELIABLE_BULK = Delivery(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_LOW)
RELIABLE = Delivery(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA)
TELEMETRY = Delivery(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_HIGH)
QUERY_PRIORITY = zenoh.Priority.INTERACTIVE_HIGH


@dataclass(frozen=True)
class Keys:
    """Key expressions for one deployment prefix."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if not self.prefix or any(c in self.prefix for c in "*$?#") or self.prefix.strip("/") != self.prefix:
            raise ValueError(f"invalid key prefix {self.prefix!r}: no wildcards, no leading/trailing '/'")

    # Liveliness: one token per running service instance.
    def alive(self, service: str, instance: str) -> str:
        return f"{self.prefix}/alive/{service}/{instance}"

    def alive_all(self, service: str = "*") -> str:
        return f"{self.prefix}/alive/{service}/*"

    def parse_alive(self, key: str) -> tuple[str, str]:
        """``flo/alive/<service>/<instance>`` -> (service, instance)."""
        parts = key[len(self.prefix) + 1 :].split("/")
        if len(parts) != 3 or parts[0] != "alive":
            raise ValueError(f"not a liveliness key: {key}")
        return parts[1], parts[2]

    # Per-instance queryables.
    def info(self, service: str, instance: str) -> str:
        return f"{self.prefix}/{service}/{instance}/info"

    def info_all(self, service: str = "*") -> str:
        return f"{self.prefix}/{service}/*/info"

    # Service-wide request/reply endpoints (any instance of the service may answer).
    def endpoint(self, service: str, name: str) -> str:
        return f"{self.prefix}/{service}/{name}"

    # Per-instance request/reply endpoints (exactly that instance answers).
    def instance_endpoint(self, service: str, instance: str, name: str) -> str:
        return f"{self.prefix}/{service}/{instance}/{name}"

    # Streams.
    def rollouts(self, actor: str = "*") -> str:
        return f"{self.prefix}/rollouts/{actor}"

    def policy(self) -> str:
        return f"{self.prefix}/policy"

    def transitions(self) -> str:
        return f"{self.prefix}/transitions"

    def events(self, service: str = "*") -> str:
        return f"{self.prefix}/events/{service}"

    # Goals shared between classifier instances.
    def goal(self, goal_id: str = "*") -> str:
        """A goal, whole, from whichever classifier instance holds it (a queryable of each instance)."""
        return f"{self.prefix}/goals/{goal_id}"

    def forgotten(self) -> str:
        """Publication: a goal forgotten, so every classifier instance drops it."""
        return f"{self.prefix}/forgotten"
