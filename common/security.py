"""A lab's TLS certificates and bus credentials (``flo certs DIR``), and what a Zenoh config needs of them.

``DIR`` holds ``ca.crt`` (the lab's own certificate authority; its key ``ca.key`` signs), ``router.key`` /
``router.crt`` (the router's certificate, valid for the host names and addresses given), ``users.txt`` (the
router's ``user:password`` dictionary) and ``credentials/<user>`` (one user's password, mode 0600). Users:
one per service (``classifier``, ``actors``, ``learner``, ``planner``: a service logs in as its own name)
and ``operator`` (the ``flo`` command, notebooks, tests). Keys and passwords are readable by the owner only.

Made with ``openssl``, which is on every machine we run on.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import subprocess
import tempfile
from pathlib import Path

from common.keys import SERVICES

USERS = (*SERVICES, "operator")
CA_DAYS = 3650
HOST_DAYS = 825


class SecurityError(ValueError):
    """A secure directory that is incomplete, or credentials that are not there."""


def make_certs(directory: str | Path, hosts: tuple[str, ...] = ("localhost", "127.0.0.1")) -> Path:
    """Create the CA, the router certificate for ``hosts`` and every user's password under ``directory``
    (refusing to overwrite an existing CA: every credential signed by it would change)."""
    out = Path(directory)
    if (out / "ca.crt").exists():
        raise SecurityError(f"{out} already holds a CA; use another directory or remove it first")
    (out / "credentials").mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(out / "ca.key"),
            "-out", str(out / "ca.crt"), "-days", str(CA_DAYS), "-subj", "/CN=flo lab CA")  # fmt: skip
    names = [f"IP:{h}" if _is_ip(h) else f"DNS:{h}" for h in hosts]
    with tempfile.NamedTemporaryFile("w", suffix=".ext", delete=False) as ext:
        ext.write(f"subjectAltName={','.join(names)}\nbasicConstraints=CA:FALSE\n")
    try:
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(out / "router.key"),
                "-out", str(out / "router.csr"), "-subj", f"/CN={hosts[0]}")  # fmt: skip
        openssl("x509", "-req", "-in", str(out / "router.csr"), "-CA", str(out / "ca.crt"),
                "-CAkey", str(out / "ca.key"), "-CAcreateserial", "-out", str(out / "router.crt"),
                "-days", str(HOST_DAYS), "-extfile", ext.name)  # fmt: skip
    finally:
        os.unlink(ext.name)
    (out / "router.csr").unlink()
    lines = []
    for user in USERS:
        password = secrets.token_urlsafe(18)
        _write_private(out / "credentials" / user, password + "\n")
        lines.append(f"{user}:{password}")
    _write_private(out / "users.txt", "\n".join(lines) + "\n")
    for key in ("ca.key", "router.key"):
        os.chmod(out / key, 0o600)
    return out


SERVICE_USERS = list(SERVICES)
PUBLIC_QUERIES = [
    "{p}/*/*/info",
    "{p}/classifier/adapt",
    "{p}/classifier/score",
    "{p}/classifier/goals",
    "{p}/actors/evaluate",
    "{p}/actors/*/evaluate",
    "{p}/learner/jobs",
    "{p}/learner/status",
    "{p}/learner/list",
    "{p}/planner/plan",
    "{p}/planner/jobs",
    "{p}/planner/status",
    "{p}/planner/list",
    "{p}/policy",
]
"""Endpoints anyone logged in may query (``forget`` and ``cancel`` are the operator's)."""
OPERATOR_QUERIES = ["{p}/classifier/forget", "{p}/learner/cancel", "{p}/planner/cancel"]
DECLARATIONS = [
    "declare_subscriber",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
]


def access_control(prefix: str) -> dict[str, object]:
    """The router's Zenoh ``access_control``: everything denied unless a rule allows it. Anyone logged in may
    listen, query the public endpoints and take part in liveliness; services serve queries and publish
    telemetry; only the learner publishes policy weights, only actors publish rollouts, only the operator
    may forget goals and cancel jobs; classifier instances fetch each other's goals and announce forgotten
    ones."""

    def keys(patterns: list[str]) -> list[str]:
        return [k.format(p=prefix) for k in patterns]

    everything = [f"{prefix}/**"]
    everyone = [*SERVICE_USERS, "operator"]
    rules = [
        ("declare", DECLARATIONS, ["ingress", "egress"], everything),
        ("liveliness", ["liveliness_query"], ["ingress", "egress"], everything),
        ("listen", ["put"], ["egress"], everything),
        ("get-replies", ["reply"], ["egress"], everything),
        ("public-queries", ["query"], ["ingress"], keys(PUBLIC_QUERIES)),
        ("operator-queries", ["query"], ["ingress"], keys(OPERATOR_QUERIES)),
        ("serve", ["query"], ["egress"], everything),
        ("answer", ["reply"], ["ingress"], everything),
        ("telemetry", ["put"], ["ingress"], [f"{prefix}/events/**"]),
        ("policy", ["put"], ["ingress"], [f"{prefix}/policy"]),
        ("rollouts", ["put"], ["ingress"], [f"{prefix}/rollouts/**"]),
        ("goal-fetch", ["query"], ["ingress"], [f"{prefix}/goals/*"]),
        ("goal-forgotten", ["put"], ["ingress"], [f"{prefix}/forgotten"]),
    ]
    grants = {
        "everyone": (everyone, ["declare", "liveliness", "listen", "get-replies", "public-queries"]),
        "services": (SERVICE_USERS, ["serve", "answer", "telemetry"]),
        "operator": (["operator"], ["operator-queries"]),
        "learner": (["learner"], ["policy"]),
        "actors": (["actors"], ["rollouts"]),
        "classifier": (["classifier"], ["goal-fetch", "goal-forgotten"]),  # goals shared between instances
    }
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": rid, "messages": msgs, "flows": flows, "permission": "allow", "key_exprs": ks}
            for rid, msgs, flows, ks in rules
        ],
        "subjects": [{"id": sid, "usernames": users} for sid, (users, _) in grants.items()],
        "policies": [{"rules": granted, "subjects": [sid]} for sid, (_, granted) in grants.items()],
    }


def password_of(directory: str | Path, user: str) -> str:
    path = Path(directory) / "credentials" / user
    if not path.is_file():
        raise SecurityError(f"no credentials for {user!r} in {directory} (made by `flo certs`)")
    return path.read_text().strip()


def require(directory: str | Path, *names: str) -> Path:
    """``directory`` with the files ``names`` in it, or a clear error."""
    base = Path(directory)
    missing = [n for n in names if not (base / n).is_file()]
    if missing:
        raise SecurityError(f"{base} lacks {', '.join(missing)}: make it with `flo certs {base}`")
    return base


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
