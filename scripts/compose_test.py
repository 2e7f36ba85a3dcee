"""`make compose-test`: the compose deployment, for real, on a Docker engine of this machine.

    python scripts/compose_test.py [--keep-up] [--port 7447]

1. An engine: Docker 20.10 and Compose v1 from apt when missing, the daemon started with host networking
   only when it is not running (``docker info`` decides). Where none can start, it says why and exits 0:
   the one case it skips.
2. Images, reused when present: the base ``flo-base:bookworm`` (debootstrap with Python and Mesa's EGL, a
   venv at /opt/venv; no registry is needed), and the project's ``flo:latest`` built by ``docker-compose
   build`` from a wheelhouse kept in ``FLO_WHEELHOUSE`` (default /var/cache/flo/wheels, made with the host's
   pip) and served to the build over HTTP on the loopback.
3. ``docker-compose -f docker-compose.yml -f docker-compose.host.yml up -d``, then from the host: every
   service alive on the bus (2 actors), a pixel goal adapted from 5 images of a rope task and scored, a
   short rope CEM job with it done, one actor container killed (SIGKILL to its process, as a crash) and
   seen restarted by its restart policy and alive again, then everything brought down.

Prints each step's time; exits 1 on the first failed check (the containers' logs go under
``runs/compose-test/``).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import http.server
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import free_tcp_endpoint

ROOT = Path(__file__).resolve().parent.parent
LOGS = ROOT / "runs" / "compose-test"
DOCKER = "/usr/bin/docker"  # the machine's /usr/local/bin/docker client has no compose plugin
COMPOSE = [
    "docker-compose",
    "-p",
    "flo-compose-test",
    "-f",
    "docker-compose.yml",
    "-f",
    "docker-compose.host.yml",
]
BASE_IMAGE = "flo-base:bookworm"
BASE_PACKAGES = "ca-certificates,python3,python3-venv,python3-pip,libegl1,libgl1,libgles2,libegl-mesa0,"
BASE_PACKAGES += "libgl1-mesa-dri,libglib2.0-0"
DOCKERD_FLAGS = [
    "--bridge=none",
    "--iptables=false",
    "--ip6tables=false",
    "--ip-forward=false",
    "--ip-masq=false",
    "--storage-driver=overlay2",
]
SERVICES = ["classifier", "actors", "actors", "learner", "planner"]
CEM_BUDGET = {"iterations": 2, "population": 16, "elites": 4, "horizon": 2}


class Skip(Exception):
    """No engine can run here."""


class Failed(Exception):
    """A check of the deployment failed."""


def run(
    cmd: list[str], log: str | None = None, timeout: float = 1800, **kwargs: Any
) -> subprocess.CompletedProcess[str]:
    """Run a command; on failure its output goes to the log and the step fails with its tail (a command
    that hangs fails after ``timeout``)."""
    try:
        done = subprocess.run(cmd, cwd=ROOT, text=True, capture_output=True, timeout=timeout, **kwargs)
    except subprocess.TimeoutExpired as exc:
        raise Failed(f"`{' '.join(cmd[:4])} ...` still running after {timeout:.0f} s") from exc
    if log is not None:
        (LOGS / log).write_text(done.stdout + done.stderr)
    if done.returncode != 0:
        tail = (done.stdout + done.stderr).strip().splitlines()[-15:]
        raise Failed(f"`{' '.join(cmd[:4])} ...` exited {done.returncode}:\n  " + "\n  ".join(tail))
    return done


def ok(cmd: list[str]) -> bool:
    try:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, timeout=60).returncode == 0
    except subprocess.TimeoutExpired:
        return False


class Steps:
    """Prints each step as it starts and its time when it ends."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        print(f"compose-test: {name} ...", flush=True)
        started = time.monotonic()
        yield
        self.times[name] = time.monotonic() - started
        print(f"compose-test: {name}: {self.times[name]:.1f} s", flush=True)


# ----- the engine --------------------------------------------------------------------------------------


def ensure_engine() -> None:
    if not (Path(DOCKER).exists() and shutil.which("docker-compose") and shutil.which("debootstrap")):
        if os.geteuid() != 0 or not shutil.which("apt-get"):
            raise Skip("no Docker engine, and no root apt-get to install docker.io and docker-compose")
        print("compose-test: installing docker.io, docker-compose and debootstrap with apt", flush=True)
        env = os.environ | {"DEBIAN_FRONTEND": "noninteractive"}
        subprocess.run(["apt-get", "update", "-q"], env=env, capture_output=True, timeout=600)
        done = subprocess.run(
            ["apt-get", "install", "-y", "-q", "docker.io", "docker-compose", "debootstrap"],
            env=env,
            capture_output=True,
            text=True,
            timeout=1200,
        )
        if done.returncode != 0:
            raise Skip(f"apt-get could not install the engine: {done.stderr.strip().splitlines()[-1:]}")
    if ok([DOCKER, "info"]):
        return
    if os.geteuid() != 0:
        raise Skip("the Docker daemon is not running and starting it needs root")
    LOGS.mkdir(parents=True, exist_ok=True)
    log = (LOGS / "dockerd.log").open("ab")
    # host networking only: bridge networks would take private address ranges this machine must not use
    subprocess.Popen(["dockerd", *DOCKERD_FLAGS], stdout=log, stderr=log, start_new_session=True)
    deadline = time.monotonic() + 60
    while not ok([DOCKER, "info"]):
        if time.monotonic() > deadline:
            raise Skip(f"dockerd did not come up within 60 s (see {LOGS / 'dockerd.log'})")
        time.sleep(1)


# ----- images ------------------------------------------------------------------------------------------


def apt_mirror() -> str:
    """The Debian mirror apt is configured with (debootstrap fetches from the same place); the public one
    on a host that is not Debian."""
    os_release = Path("/etc/os-release")
    if not (os_release.exists() and "ID=debian" in os_release.read_text()):
        return "http://deb.debian.org/debian"
    for path in [Path("/etc/apt/sources.list.d/debian.sources"), Path("/etc/apt/sources.list")]:
        if path.exists():
            for line in path.read_text().splitlines():
                words = line.split()
                if words[:1] == ["URIs:"] or words[:1] == ["deb"]:
                    url = words[1] if words[0] == "URIs:" else next(w for w in words[1:] if "://" in w)
                    if "security" not in url:
                        return url
    return "http://deb.debian.org/debian"


def unmount_under(root: str) -> None:
    """Unmount what debootstrap may leave mounted in the root (its /proc above all), deepest first, so that
    neither the image nor the clean-up reaches the host's."""
    mounts = [line.split()[1] for line in Path("/proc/mounts").read_text().splitlines()]
    for mount in sorted((m for m in mounts if m.startswith(root.rstrip("/") + "/")), reverse=True):
        subprocess.run(["umount", "-l", mount], capture_output=True)


def ensure_base_image() -> str:
    if ok([DOCKER, "image", "inspect", BASE_IMAGE]):
        return "reused"
    rootfs = tempfile.mkdtemp(prefix="flo-rootfs-")
    try:
        run(
            [
                "debootstrap",
                "--variant=minbase",
                f"--include={BASE_PACKAGES}",
                "bookworm",
                rootfs,
                apt_mirror(),
            ],
            log="debootstrap.log",
        )
        unmount_under(rootfs)
        run(["chroot", rootfs, "python3", "-m", "venv", "/opt/venv"])
        shutil.rmtree(Path(rootfs) / "var/cache/apt/archives", ignore_errors=True)
        path = "PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
        tar = subprocess.Popen(["tar", "-C", rootfs, "-c", "."], stdout=subprocess.PIPE)
        run([DOCKER, "import", "--change", f"ENV {path}", "-", BASE_IMAGE], stdin=tar.stdout)
        tar.wait()
    finally:
        unmount_under(rootfs)
        shutil.rmtree(rootfs, ignore_errors=True)
    return "built"


def requirements() -> list[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return sorted({*project["dependencies"], "torch==2.13.0", "setuptools"})


def ensure_wheelhouse(wheelhouse: Path) -> str:
    """Every wheel the image installs, fetched by the host's pip (its configuration picks the CPU torch);
    kept until the project's requirements change."""
    wanted = json.dumps(requirements())
    stamp = wheelhouse / "requirements.json"
    if stamp.exists() and stamp.read_text() == wanted:
        return "reused"
    wheelhouse.mkdir(parents=True, exist_ok=True)
    pip = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--quiet",
        "--only-binary",
        ":all:",
        "--dest",
        str(wheelhouse),
    ]
    run([*pip, *requirements()], log="wheelhouse.log")
    stamp.write_text(wanted)
    return "made"


WHEELHOUSE_PORT = 17447  # a fixed URL: the build argument that carries it is part of Docker's layer cache key


@contextlib.contextmanager
def serve(directory: Path) -> Iterator[str]:
    """The wheelhouse as a find-links page on the loopback (builds run with host networking)."""
    handler = functools.partial(_QuietHandler, directory=str(directory))
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", WHEELHOUSE_PORT), handler)
    except OSError:  # taken: any port, at the cost of rebuilding the dependency layer
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:
        pass


# ----- the mesh ----------------------------------------------------------------------------------------


def compose_env(port: int, find_links: str, scratch: Path) -> dict[str, str]:
    return os.environ | {
        "FLO_BASE_IMAGE": BASE_IMAGE,
        "FLO_APT_PACKAGES": "0",
        "FLO_PIP_NO_INDEX": "1",
        "FLO_PIP_FIND_LINKS": find_links,
        "FLO_ROUTER_PORT": str(port),
        "FLO_DATA": str(scratch / "data"),
        "FLO_RUNS": str(scratch / "runs"),
    }


def containers(env: dict[str, str], service: str) -> list[dict[str, Any]]:
    ids = run([*COMPOSE, "ps", "-q", service], env=env).stdout.split()
    return [json.loads(run([DOCKER, "inspect", i]).stdout)[0] for i in ids]


def rope_task(scratch: Path) -> tuple[Any, np.ndarray]:
    """A rope test task made on the spot, and 5 of its goal images."""
    from common.dataset import Dataset
    from flo.jobs import DEMO_COUNTS
    from services.actors.datagen.runner import generate

    ds = Dataset.open(generate("rope", scratch / "rope", counts=DEMO_COUNTS, seed=11, progress=False))
    task = ds.tasks("test")[0]
    return task, np.asarray(ds.images[np.sort(task.positives[:5])])


def connect(port: int, env: dict[str, str], timeout: float = 90) -> Any:
    """A client session to the router container, once it listens: ``up -d`` returns when the containers
    have started, before the router's Python has imported Zenoh and bound its port."""
    import zenoh

    from common.bus import BusConfig, open_session

    config = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session(config)
        except zenoh.ZError as exc:
            router = containers(env, "router")
            state = router[0]["State"] if router else {"Status": "missing"}
            if state.get("Status") != "running" or time.monotonic() > deadline:
                logs = run([*COMPOSE, "logs", "--no-color", "--tail", "20", "router"], env=env).stdout
                raise Failed(
                    f"no router at tcp/127.0.0.1:{port} ({exc}); its container is {state.get('Status')}, "
                    f"its last lines:\n  " + "\n  ".join(logs.strip().splitlines())
                ) from exc
            time.sleep(0.5)


def check_mesh(port: int, env: dict[str, str], scratch: Path, step: Steps) -> dict[str, Any]:
    from common.client import AliveWatcher, request
    from common.keys import Keys

    keys = Keys()
    report: dict[str, Any] = {}
    with step("the router listening"):
        session = connect(port, env)
    with session:
        watcher = AliveWatcher(session, keys)
        with step("every service alive on the bus"):
            if not watcher.wait_for(SERVICES, timeout=120):
                raise Failed(f"alive after 120 s: {sorted(watcher.alive)}; wanted {SERVICES}")
        task, images = rope_task(scratch)
        with step("a pixel goal adapted and scored"):
            goal = request(
                session,
                keys.endpoint("classifier", "adapt"),
                {"domain": "rope", "method": "pixel", "images": images, "name": "compose-test"},
                timeout=60,
            )
            score = request(
                session, keys.endpoint("classifier", "score"), {"goal_id": goal["goal_id"], "images": images}
            )
            if len(score["distances"]) != len(images):
                raise Failed(f"scored {len(score['distances'])} of {len(images)} images")
        with step("a rope CEM job done"):
            job = {
                "domain": "rope",
                "task": {"init": task.init, "goal": task.goal},
                "reward": {"method": "pixel", "goal_id": goal["goal_id"]},
                "budget": CEM_BUDGET,
                "name": "compose-test",
            }
            job_id = request(session, keys.endpoint("learner", "jobs"), job)["job_id"]
            deadline = time.monotonic() + 300
            while (status := request(session, keys.endpoint("learner", "status"), {"job_id": job_id}))[
                "state"
            ] not in ("done", "failed", "cancelled"):
                if time.monotonic() > deadline:
                    raise Failed(f"the CEM job was still {status['state']} after 300 s")
                time.sleep(1)
            if status["state"] != "done":
                raise Failed(f"the CEM job ended {status['state']}: {status.get('error')}")
            report["cem_final_distance"] = status["result"]["final_distance"]
        with step("an actor container killed and restarted"):
            victim = containers(env, "actors")[0]
            before = victim["RestartCount"]
            instances = {i for s, i in watcher.alive if s == "actors"}
            os.kill(victim["State"]["Pid"], signal.SIGKILL)  # a crash: `docker kill` would count as a stop
            deadline = time.monotonic() + 120
            while True:
                now = json.loads(run([DOCKER, "inspect", victim["Id"]]).stdout)[0]
                if now["RestartCount"] > before and now["State"]["Running"]:
                    break
                if time.monotonic() > deadline:
                    raise Failed("the killed actor container was not restarted within 120 s")
                time.sleep(0.5)
            # the restarted process comes up as a new instance (a random name) beside the one that never died
            deadline = time.monotonic() + 120
            while True:
                alive = {i for s, i in watcher.alive if s == "actors"}
                if alive - instances and len(alive) == 2:
                    break
                if time.monotonic() > deadline:
                    raise Failed(
                        f"actors alive after the restart: {sorted(alive)}, before {sorted(instances)}"
                    )
                watcher.next_event(0.5)
            report["actor_restarts"] = now["RestartCount"] - before
        watcher.close()
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--port", type=int, default=0, help="the router's port on the host (default: a free one)"
    )
    parser.add_argument("--keep-up", action="store_true", help="leave the mesh running at the end")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    LOGS.mkdir(parents=True, exist_ok=True)
    step = Steps()
    wheelhouse = Path(os.environ.get("FLO_WHEELHOUSE", "/var/cache/flo/wheels"))
    try:
        with step("engine"):
            ensure_engine()
    except Skip as exc:
        print(f"compose-test: SKIPPED: {exc}", flush=True)
        return 0
    port = args.port or int(free_tcp_endpoint().rsplit(":", 1)[1])  # host networking: 7447 may be in use
    scratch = Path(tempfile.mkdtemp(prefix="flo-compose-"))
    env: dict[str, str] = {}
    failed = False
    try:
        with step("base image"):
            print(f"compose-test: base image {ensure_base_image()}", flush=True)
        with step("wheelhouse"):
            print(f"compose-test: wheelhouse {wheelhouse} {ensure_wheelhouse(wheelhouse)}", flush=True)
        with serve(wheelhouse) as find_links, step("project image (docker-compose build)"):
            env = compose_env(port, find_links, scratch)
            run([*COMPOSE, "build", "router"], log="build.log", env=env)
        with step("docker-compose up -d"):
            run([*COMPOSE, "up", "-d", "--no-build"], log="up.log", env=env)
        report = check_mesh(port, env, scratch, step)
        print(f"compose-test: {json.dumps(report)}", flush=True)
    except Exception as exc:  # noqa: BLE001 - a check that failed, or a request that raised: both end the run with logs
        failed = True
        what = str(exc) if isinstance(exc, Failed) else f"{type(exc).__name__}: {exc}"
        print(f"compose-test: FAILED: {what}", file=sys.stderr, flush=True)
        return 1
    finally:
        if env:
            with contextlib.suppress(Failed):
                logs = run([*COMPOSE, "logs", "--no-color"], log="services.log", env=env).stdout
                if failed:  # CI keeps only what is printed
                    print("compose-test: the services' last lines:", file=sys.stderr)
                    print("\n".join(logs.strip().splitlines()[-40:]), file=sys.stderr, flush=True)
            if not args.keep_up:
                with step("docker-compose down"):
                    subprocess.run(
                        [*COMPOSE, "down", "--timeout", "10"],
                        cwd=ROOT,
                        env=env,
                        capture_output=True,
                        timeout=300,
                    )
        shutil.rmtree(scratch, ignore_errors=True)
        total = sum(step.times.values())
        print(
            "compose-test: " + ", ".join(f"{k} {v:.0f} s" for k, v in step.times.items()) + f"; {total:.0f} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
