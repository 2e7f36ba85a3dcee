"""The mesh across hosts: three network namespaces with their own addresses, made by the test, joined by veth
links to the router's host, each service started as an operator would on its own machine
(``python -m services.<name> --connect tcp/ROUTER:7447``). Needs root and ``ip``; skipped otherwise.

Hosts: ``router`` (``flo router``, listening on one address per link), ``gpu`` (the classifier) and
``workers`` (a rope actor, a navigation actor, the learner, and the client that drives the jobs).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SUBNET = "10.213"  # addresses exist only inside the namespaces this test makes
PORT = 7447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def _usable() -> str | None:
    if os.geteuid() != 0:
        return "needs root to make network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2's ip"
    probe = f"flo-probe-{os.getpid()}"
    try:
        _ip("netns", "add", probe)
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"cannot make a network namespace here: {getattr(exc, 'stderr', exc)}"
    _ip("netns", "del", probe)
    return None


class Hosts:
    """Namespaces ``router``, ``gpu`` and ``workers``; link ``i`` joins the router to host ``i`` on its /30."""

    def __init__(self) -> None:
        tag = os.getpid() % 100_000
        self.ns = {name: f"flo-{name[0]}{tag}" for name in ("router", "gpu", "workers")}
        self.addr: dict[str, str] = {}  # host -> its address; router_<host> -> the router's on that link
        self.links: dict[str, tuple[str, str]] = {}  # host -> (router-side veth, host-side veth)
        self.procs: list[subprocess.Popen[bytes]] = []

    def up(self) -> None:
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for i, host in enumerate(("gpu", "workers"), start=1):
            a, b = f"fr{i}{self.ns[host][-5:]}", f"fh{i}{self.ns[host][-5:]}"
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "netns", self.ns["router"])
            _ip("link", "set", b, "netns", self.ns[host])
            self.addr[f"router_{host}"], self.addr[host] = f"{SUBNET}.{i}.1", f"{SUBNET}.{i}.2"
            _ip("-n", self.ns["router"], "addr", "add", f"{SUBNET}.{i}.1/30", "dev", a)
            _ip("-n", self.ns[host], "addr", "add", f"{SUBNET}.{i}.2/30", "dev", b)
            _ip("-n", self.ns["router"], "link", "set", a, "up")
            _ip("-n", self.ns[host], "link", "set", b, "up")
            self.links[host] = (a, b)

    def router_endpoint(self, host: str) -> str:
        return f"tcp/{self.addr[f'router_{host}']}:{PORT}"

    def start(self, host: str, *argv: str, log: Path) -> subprocess.Popen[bytes]:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        out = log.open("wb")
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns[host], sys.executable, *argv],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        self.procs.append(proc)
        return proc

    def run(self, host: str, code: str, timeout: float) -> dict:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        done = subprocess.run(
            ["ip", "netns", "exec", self.ns[host], sys.executable, "-c", code],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        assert done.returncode == 0, done.stdout + done.stderr
        return json.loads(done.stdout.strip().splitlines()[-1])

    def start_mesh(self, logs: Path, actors: tuple[tuple[str, ...], ...]) -> None:
        """The router, the classifier on ``gpu``, then on ``workers`` one actor per entry of ``actors`` (its
        flags) and the learner, each as an operator would start it on its own machine."""
        listen = ",".join(self.router_endpoint(host) for host in ("gpu", "workers"))
        router = self.start("router", "-m", "flo", "router", "--listen", listen, log=logs / "router.log")
        # The others exit if the router is not there yet: wait until it listens (seconds on a loaded machine).
        deadline = time.monotonic() + 60
        while "listening on" not in (logs / "router.log").read_text(errors="replace"):
            assert router.poll() is None and time.monotonic() < deadline, (logs / "router.log").read_text()
            time.sleep(0.1)
        gpu, workers = (
            ("--connect", self.router_endpoint("gpu")),
            ("--connect", self.router_endpoint("workers")),
        )
        classifier = ("--goals-dir", str(logs / "goals"), "--checkpoint-dir", str(logs / "none"))
        self.start("gpu", "-m", "services.classifier", *gpu, *classifier, log=logs / "classifier.log")
        for i, flags in enumerate(actors):
            self.start("workers", "-m", "services.actors", *workers, *flags, log=logs / f"actor{i}.log")
        runs = ("--runs-dir", str(logs / "jobs"))
        self.start("workers", "-m", "services.learner", *workers, *runs, log=logs / "learner.log")

    def down(self) -> None:
        for proc in self.procs:
            proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)  # its veth ends go with it


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hosts]:
    reason = _usable()
    if reason:
        pytest.skip(reason)
    logs = tmp_path_factory.mktemp("hosts")
    h = Hosts()
    try:
        h.up()
        h.start_mesh(logs, actors=(("--domain", "rope", "--no-stream"), ("--domain", "nav")))
        yield h
    finally:
        h.down()


CLIENT = """
import json, time, numpy as np, zenoh
from common.bus import BusConfig, open_session
from common.client import AliveWatcher, request
from tests.learner.test_cem import _task
from tests.learner.test_dqn import TASK as NAV_TASK
bus = BusConfig(mode="client", connect=("{endpoint}",))
with open_session(bus) as s:
    w = AliveWatcher(s, bus.keys)
    assert w.wait_for(["classifier", "actors", "actors", "learner"], timeout=90), sorted(w.alive)
    w.close()
    time.sleep(1.0)
    out = {{}}
    scene, image = _task()
    jobs = {{
        "cem": {{"domain": "rope", "reward": {{"method": "pixel", "images": np.repeat(image[None], 5, 0)}},
                "task": scene, "budget": {{"iterations": 3, "population": 24, "elites": 4, "horizon": 2}}}},
        "dqn": {{"domain": "nav", "algorithm": "dqn", "reward": {{"method": "oracle"}},
                "task": NAV_TASK,
                "budget": {{"steps": 800, "learning_starts": 100, "publish_every": 100, "checkpoint_every": 400}}}},
    }}
    for name, job in jobs.items():
        started = time.monotonic()
        job_id = request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"]
        while (st := request(s, bus.keys.endpoint("learner", "status"), {{"job_id": job_id}}, timeout=30))["state"] == "running":
            time.sleep(0.3)
        out[name] = {{"state": st["state"], "error": st.get("error"), "seconds": time.monotonic() - started,
                     "progress": {{k: v for k, v in st["progress"].items() if isinstance(v, (int, float, str))}}}}
    print(json.dumps(out))
"""


def test_jobs_complete_across_three_hosts(hosts: Hosts) -> None:
    code = CLIENT.format(endpoint=hosts.router_endpoint("workers"))
    out = hosts.run("workers", code, timeout=300)
    assert out["cem"]["state"] == "done", out
    assert out["dqn"]["state"] == "done", out
    assert out["dqn"]["progress"]["env_steps"] == 800 and out["dqn"]["progress"]["gaps"] == 0, out
    print(f"across hosts: CEM job {out['cem']['seconds']:.1f} s, DQN job {out['dqn']['seconds']:.1f} s")


CUT = """
import json, subprocess, time, numpy as np
from common.bus import BusConfig, open_session
from common.client import AliveWatcher, request
from tests.learner.test_cem import _task
bus = BusConfig(mode="client", connect=("{endpoint}",))

def link(state):
    subprocess.run(["ip", "-n", "{router_ns}", "link", "set", "{veth}", state], check=True)

with open_session(bus) as s:
    w = AliveWatcher(s, bus.keys)
    assert w.wait_for(["classifier", "actors", "actors", "learner"], timeout=90), sorted(w.alive)
    scene, image = _task()
    job = {{"domain": "rope", "reward": {{"method": "pixel", "images": np.repeat(image[None], 5, 0)}},
           "task": scene, "budget": {{"iterations": 8, "population": 24, "elites": 4, "horizon": 2}}}}
    job_id = request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"]
    status = lambda: request(s, bus.keys.endpoint("learner", "status"), {{"job_id": job_id}}, timeout=30)
    while status()["progress"]["iteration"] < 1:
        time.sleep(0.1)
    link("down")  # the classifier's host is cut off from the router
    cut = time.monotonic()
    while "classifier" in {{name for name, _ in w.alive}} and time.monotonic() - cut < 30:
        w.next_event(0.5)
    gone = time.monotonic() - cut
    time.sleep(max(0.0, {cut_s} - gone))
    link("up")
    back = w.wait_for(["classifier"], timeout=60)
    while (st := status())["state"] == "running":
        time.sleep(0.3)
    print(json.dumps({{"state": st["state"], "error": st.get("error"), "liveliness_lost_after_s": gone,
                      "classifier_back": back, "retries": st["progress"]["retries"],
                      "iteration": st["progress"]["iteration"]}}))
"""


def test_a_cut_link_does_not_end_the_job(hosts: Hosts) -> None:
    code = CUT.format(
        endpoint=hosts.router_endpoint("workers"),
        router_ns=hosts.ns["router"],
        veth=hosts.links["gpu"][0],
        cut_s=12.0,  # past the 10 s Zenoh lease: the sessions close and have to come back
    )
    out = hosts.run("workers", code, timeout=300)
    assert out["liveliness_lost_after_s"] < 30, out  # the cut was seen
    assert out["classifier_back"], out
    assert out["state"] == "done" and out["iteration"] == 8, out
    assert out["retries"] > 0, out  # scores asked again while the classifier was out of reach
    print(f"link cut: classifier gone after {out['liveliness_lost_after_s']:.1f} s, back, job done")
