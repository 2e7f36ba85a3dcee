"""Start the embedded router and the services, as threads of one process or as separate processes.

Tests use :class:`Mesh` to start services in-process; ``flo up`` uses it for real runs. Processes are started
with ``spawn`` and open their sessions only after they start (Zenoh runs on tokio, which does not survive
``fork``). Each child asks the kernel to send it SIGTERM when its parent dies, so a killed launcher leaves no
orphans; a watchdog thread and, for a child that cannot run Python any more, a reaper process
(:mod:`flo.reaper`) make sure of it.
"""

from __future__ import annotations

import ctypes
import dataclasses
import importlib
import logging
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from common.bus import BusConfig, EmbeddedRouter
from common.entry import configure_logging, install_signal_handlers, run_service
from common.keys import SERVICES
from common.runtime import Service

log = logging.getLogger(__name__)

SERVICE_CLASSES = {name: f"services.{name}.service" for name in SERVICES}
STOP_TIMEOUT_S = 5.0
ORPHAN_POLL_S = 0.5
BACKOFF_S = 1.0  # the first restart's delay; it doubles with each quick exit in a row
BACKOFF_MAX_S = 30.0
STABLE_S = 60.0  # a process that ran this long before it exited starts again after BACKOFF_S


def service_class(name: str) -> type[Service]:
    if name not in SERVICE_CLASSES:
        raise ValueError(f"unknown service {name!r}; expected some of {', '.join(SERVICES)}")
    cls: type[Service] = importlib.import_module(SERVICE_CLASSES[name]).SERVICE
    return cls


@dataclass
class ServiceSpec:
    """One service instance to start."""

    name: str
    config: Any = None
    instance: str | None = None


@dataclass
class Mesh:
    """A running set of services (and, unless ``connect`` is given, the embedded router they use)."""

    specs: list[ServiceSpec]
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    procs: bool = False
    prefix: str = "flo"
    stop: threading.Event = field(default_factory=threading.Event)
    restart: bool = False
    """Processes only: :meth:`supervise` starts a service that exited again, after a backoff."""
    secure: str | None = None
    """A ``flo certs`` directory: the router and every service on TLS with user/password log-in."""
    _router: EmbeddedRouter | None = field(default=None, init=False)
    _threads: list[threading.Thread] = field(default_factory=list, init=False)
    _procs: list[multiprocessing.process.BaseProcess] = field(default_factory=list, init=False)
    _supervised: list[_Supervised] = field(default_factory=list, init=False)

    @property
    def client_bus(self) -> BusConfig:
        return BusConfig(
            mode="client", connect=self.connect or self.listen, prefix=self.prefix, secure=self.secure
        )

    def start(self) -> Mesh:
        if not self.connect:
            self._router = EmbeddedRouter(
                listen=self.listen, prefix=self.prefix, secure=self.secure
            ).__enter__()
        bus = self.client_bus
        for spec in self.specs:
            cls = service_class(spec.name)
            config = spec.config if spec.config is not None else cls.Config()
            if self.procs:
                # A fixed instance name: a restarted service comes back under the name it had.
                entry = _Supervised(spec, config, spec.instance or uuid.uuid4().hex[:8])
                self._supervised.append(entry)
                self._spawn(entry)
            else:
                thread = threading.Thread(
                    target=_thread_main,
                    args=(cls, bus, config, self.stop, spec.instance),
                    name=f"flo-{spec.name}",
                    daemon=True,
                )
                thread.start()
                self._threads.append(thread)
        return self

    def _spawn(self, entry: _Supervised) -> None:
        ctx = multiprocessing.get_context("spawn")
        proc = ctx.Process(
            target=_process_main,
            # plain dicts cross the process boundary, so children rebuild typed configs themselves
            args=(
                entry.spec.name,
                self.client_bus.to_dict(),
                _as_dict(entry.config),
                entry.instance,
                logging.getLogger().level,
                os.getpid(),
                {"restarts": entry.restarts, "last_exit": entry.last_exit},
            ),
            name=f"flo-{entry.spec.name}",
        )
        proc.start()
        if entry.proc is not None:
            self._procs.remove(entry.proc)
        entry.proc, entry.started, entry.due = proc, time.monotonic(), None
        self._procs.append(proc)

    def alive(self) -> bool:
        return all(t.is_alive() for t in self._threads) and all(p.is_alive() for p in self._procs)

    def supervise(self) -> list[str]:
        """With ``restart``: start again, after a backoff, every service process that exited; returns a line
        per exit and per restart. Call it periodically (``flo up`` does, every 0.2 s)."""
        events: list[str] = []
        if not self.restart or self.stop.is_set():
            return events
        now = time.monotonic()
        for entry in self._supervised:
            proc = entry.proc
            if proc is None or proc.is_alive():
                continue
            name = f"{entry.spec.name}/{entry.instance}"
            if entry.due is None:
                entry.last_exit = _exit_cause(proc.exitcode)
                ran = now - entry.started
                entry.failures = 0 if ran >= STABLE_S else entry.failures + 1
                delay = min(BACKOFF_MAX_S, BACKOFF_S * 2 ** max(entry.failures - 1, 0))
                entry.due = now + delay
                events.append(
                    f"{name} exited ({entry.last_exit}) after {ran:.0f} s; restarting in {delay:.0f} s"
                )
            elif now >= entry.due:
                entry.restarts += 1
                self._spawn(entry)
                events.append(f"{name} restarted (restart {entry.restarts})")
        return events

    def status(self) -> list[dict[str, Any]]:
        """Each service process: name, instance, pid, alive, restarts, last exit cause."""
        return [
            {
                "name": e.spec.name,
                "instance": e.instance,
                "pid": e.proc.pid if e.proc else None,
                "alive": bool(e.proc and e.proc.is_alive()),
                "restarts": e.restarts,
                "last_exit": e.last_exit,
            }
            for e in self._supervised
        ]

    def close(self) -> None:
        self.stop.set()
        for proc in self._procs:
            if proc.is_alive() and proc.pid is not None:
                os.kill(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        for proc in self._procs:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                log.warning("%s did not stop within %.0f s; killing it", proc.name, STOP_TIMEOUT_S)
                proc.kill()
                proc.join()
        stuck = [t.name for t in self._threads if t.is_alive()]
        if stuck:
            log.warning("service threads still running after stop: %s", stuck)
        if self._router is not None:
            self._router.__exit__(None, None, None)
            self._router = None

    def __enter__(self) -> Mesh:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _thread_main(
    cls: type[Service], bus: BusConfig, config: Any, stop: threading.Event, instance: str | None
) -> None:
    try:
        run_service(cls, bus, config, stop, instance)
    except Exception:
        log.exception("service %s crashed", cls.name)
        raise


@dataclass
class _Supervised:
    """A service process of a mesh and its restart record."""

    spec: ServiceSpec
    config: Any
    instance: str
    proc: multiprocessing.process.BaseProcess | None = None
    started: float = 0.0
    due: float | None = None  # when it is to be started again
    restarts: int = 0
    failures: int = 0  # exits in a row, each within STABLE_S of its start: the backoff doubles with them
    last_exit: str | None = None


def _exit_cause(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _process_main(
    name: str,
    bus: dict[str, Any],
    config: dict[str, Any] | None,
    instance: str | None,
    log_level: int,
    parent_pid: int,
    supervisor: dict[str, Any] | None = None,
) -> None:
    _die_with_parent(parent_pid)
    reaper = _start_reaper(parent_pid)
    if supervisor:  # the service's info reports them (`flo status`)
        os.environ["FLO_RESTARTS"] = str(supervisor["restarts"])
        if supervisor["last_exit"]:
            os.environ["FLO_LAST_EXIT"] = str(supervisor["last_exit"])
    configure_logging(logging.getLevelName(log_level or logging.INFO))
    stop = threading.Event()
    install_signal_handlers(stop)
    threading.Thread(
        target=_exit_when_orphaned, args=(parent_pid, stop), name="flo-orphan-watch", daemon=True
    ).start()
    cls = service_class(name)
    typed = cls.Config(**config) if config is not None else cls.Config()
    run_service(cls, BusConfig.from_dict(bus), typed, stop, instance)
    reaper.kill()
    reaper.wait()


def _as_dict(config: Any) -> dict[str, Any] | None:
    return (
        dataclasses.asdict(config)
        if dataclasses.is_dataclass(config) and not isinstance(config, type)
        else None
    )


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGTERM this process when its parent exits (PR_SET_PDEATHSIG), so no orphan outlives a kill -9."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except OSError:
        return
    # The parent may have died while this process was still booting, before prctl took effect. An orphan
    # is re-parented to init or to a subreaper (CI harnesses, tini), so compare with the launcher's pid.
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def _start_reaper(parent_pid: int) -> subprocess.Popen[bytes]:
    """The last resort, for a service that cannot stop itself once its launcher is gone: see flo.reaper.

    Started from the main thread: the reaper dies with the thread that started it (PR_SET_PDEATHSIG)."""
    grace_s = STOP_TIMEOUT_S + 2 * ORPHAN_POLL_S  # after the service's own watchdog would have exited
    reaper = os.path.join(os.path.dirname(__file__), "reaper.py")
    return subprocess.Popen(
        [sys.executable, "-I", "-S", reaper, str(os.getpid()), str(parent_pid), str(grace_s)],
        stdin=subprocess.DEVNULL,
    )


def _exit_when_orphaned(parent_pid: int, stop: threading.Event) -> None:
    """Stop when the launcher is gone; if the graceful stop hangs, exit anyway: nobody is left to kill us.

    Keeps watching during a normal stop too: a stop that hangs while the launcher is killed must still end."""
    while os.getppid() == parent_pid:
        time.sleep(ORPHAN_POLL_S)
    stop.set()
    time.sleep(STOP_TIMEOUT_S)
    log.error(
        "launcher %d is gone and the service did not stop within %.0f s; exiting", parent_pid, STOP_TIMEOUT_S
    )
    os._exit(1)


def specs_for(
    services: list[str], actors: int = 1, configs: dict[str, Any] | None = None
) -> list[ServiceSpec]:
    configs = configs or {}
    specs: list[ServiceSpec] = []
    for name in services:
        service_class(name)  # validate early, with a clear message
        count = actors if name == "actors" else 1
        specs.extend(ServiceSpec(name, configs.get(name)) for _ in range(count))
    return specs
