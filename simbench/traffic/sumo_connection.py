"""One SUMO simulation behind one API, in this process (libsumo) or in a child process (TraCI).

libsumo and traci expose the same calls (``vehicle``, ``lane``, ``route``, ``simulation``
domains, ``simulationStep``, the ``VAR_*`` constants), so the SUMO code of simbench is written
once against a `SumoConnection` and the interface is a config value:

- ``libsumo``: SUMO is linked into this process; the fastest, but one simulation per process
  (a C++ singleton) and a crash inside SUMO (segfault) takes the whole process down.
- ``traci``: SUMO runs as a child process (the ``sumo`` binary of the `eclipse-sumo` package)
  and is driven over a local socket; slower per call, any number per process, and a crash of
  SUMO is a `SumoCrashed` (a `FatalTraCIError`) in this process, after which a new connection
  starts a fresh SUMO. Every socket call has a timeout (`TRACI_TIMEOUT_S` unless the caller
  gives one: the env's ``traffic.traci_timeout_s``), so a hung SUMO is an error too, not a
  hang; `close` kills a child that does not exit in time, and a stopped one (SIGSTOP, a
  debugger) at once.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from simbench.errors import ConfigError, MissingDependencyError, SimbenchError
from simbench.sumo_install import sumo_env, sumo_tool

SUMO_INTERFACES = ("libsumo", "traci")
# SUMO's --collision.action values (its default is "teleport").
COLLISION_ACTIONS = ("none", "warn", "teleport", "remove")
# Seconds a TraCI call may wait for SUMO (one step of a large network takes milliseconds, the
# slowest seen, LuSTMotorway's, about 2 s): how long a hung child goes unnoticed.
TRACI_TIMEOUT_S = 30.0
MAX_TRACI_TIMEOUT_S = 3600.0
# Seconds `close` waits for the SUMO child to exit before killing it.
TRACI_EXIT_S = 10.0
# Seconds the SUMO child may take to load the network and accept the connection.
TRACI_START_S = 60.0
_PORT_TRIES = 5
_LABELS = itertools.count()


class SumoStartError(SimbenchError):
    """SUMO did not start (the network or an option was rejected, or the child died)."""


def check_interface(key: str, value: str) -> None:
    if value not in SUMO_INTERFACES:
        raise ConfigError(f"{key} must be one of {', '.join(SUMO_INTERFACES)}, got {value!r}")


class SumoConnection:
    """A started SUMO simulation: the libsumo/traci domains plus `step`, `close`, `alive`.

    Attributes mirror libsumo's module: ``vehicle``, ``lane``, ``route``, ``simulation``,
    ``trafficlight``, the ``VAR_*`` and ``TL_*`` constants, and ``errors`` (the exception
    types a SUMO call may raise)."""

    interface: str

    def __getattr__(self, name: str) -> Any:  # VAR_* and TL_* constants
        if name.startswith(("VAR_", "TL_")):
            return getattr(self._constants, name)
        raise AttributeError(name)

    def step(self) -> None:
        raise NotImplementedError

    def alive(self) -> bool:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def version(self) -> str:
        raise NotImplementedError


class LibsumoConnection(SumoConnection):
    interface = "libsumo"

    def __init__(self, cmd: list[str]) -> None:
        ls = libsumo_module()
        self._ls = ls
        self._constants = ls
        self.errors: tuple[type[BaseException], ...] = (ls.TraCIException, ls.FatalTraCIError)
        try:
            ls.start(cmd)
        except self.errors as exc:
            raise SumoStartError(str(exc)) from None
        self.vehicle, self.lane, self.route = ls.vehicle, ls.lane, ls.route
        self.simulation, self.trafficlight = ls.simulation, ls.trafficlight

    def step(self) -> None:
        self._ls.simulationStep()

    def alive(self) -> bool:
        return bool(self._ls.simulation.isLoaded())

    def close(self) -> None:
        try:
            if self._ls.simulation.isLoaded():
                self._ls.close()
        except self.errors:
            pass  # already gone

    def version(self) -> str:
        return str(self._ls.getVersion()[1])


class TraciConnection(SumoConnection):
    interface = "traci"

    def __init__(self, cmd: list[str], timeout_s: float = TRACI_TIMEOUT_S) -> None:
        try:
            import traci
            import traci.constants
        except ImportError:
            raise MissingDependencyError(
                "the traci interface needs traci: pip install traci"
            ) from None
        self._constants = traci.constants
        # OSError: the socket timed out or broke (SUMO hung or died between calls).
        self.errors = (traci.TraCIException, traci.FatalTraCIError, OSError)
        self._process: subprocess.Popen[bytes] | None = None
        self._conn = _launch([sumo_tool("sumo"), *cmd[1:]])
        self._process = self._conn._process
        self.timeout_s = timeout_s
        self._conn._socket.settimeout(timeout_s)  # traci sets none
        self.vehicle, self.lane, self.route = self._conn.vehicle, self._conn.lane, self._conn.route
        self.simulation, self.trafficlight = self._conn.simulation, self._conn.trafficlight

    @property
    def pid(self) -> int | None:
        """The SUMO child's process id (None once closed)."""
        return self._process.pid if self._process is not None else None

    def step(self) -> None:
        self._conn.simulationStep()

    def alive(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def close(self) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        try:
            self._conn.close(wait=False)
        except self.errors:
            pass  # SUMO already gone (crashed or killed): nothing to say goodbye to
        finally:
            _forget(self._conn)
        if _stopped(process.pid):  # it cannot exit by itself: no point in waiting
            process.kill()
        try:
            process.wait(TRACI_EXIT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(TRACI_EXIT_S)

    def version(self) -> str:
        return str(self._conn.getVersion()[1])


def _launch(cmd: list[str]) -> Any:
    """Start SUMO `cmd` as a child serving TraCI on a free local port and connect to it.

    traci.start would print each retry to stdout and sleep a second between them; this polls
    every 10 ms, turns SUMO's exit before or during the handshake into a `SumoStartError`
    with its error line (a port taken between choosing and binding it is retried on another
    port), and gives up after `TRACI_START_S`."""
    from traci import connection
    from traci.exceptions import FatalTraCIError, TraCIException
    from traci.main import getFreeSocketPort

    label = f"simbench-{os.getpid()}-{next(_LABELS)}"
    deadline = time.monotonic() + TRACI_START_S
    message = ""
    for _ in range(_PORT_TRIES):
        port = getFreeSocketPort()
        with tempfile.TemporaryFile() as err:  # a file, not a pipe: a full pipe would block SUMO
            process = subprocess.Popen(
                [*cmd, "--remote-port", str(port)],
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=sumo_env(),
            )
            conn = None
            while conn is None and process.poll() is None:
                try:
                    conn = connection.Connection("localhost", port, process, None, False, label)
                except OSError:
                    if time.monotonic() > deadline:
                        process.kill()
                        process.wait()
                        raise SumoStartError(
                            f"SUMO accepted no TraCI connection within {TRACI_START_S:g} s"
                        ) from None
                    time.sleep(0.01)
            if conn is not None:
                try:
                    conn._socket.settimeout(TRACI_START_S)
                    conn.getVersion()  # the handshake; fails if SUMO died loading the network
                    return conn
                except (TraCIException, FatalTraCIError, OSError):
                    _forget(conn)
                    try:
                        process.wait(TRACI_EXIT_S)
                    except subprocess.TimeoutExpired:
                        process.kill()
                        process.wait()
            message = _error_line(err, process.returncode)
        if "bind" not in message and "in use" not in message:
            raise SumoStartError(message)
    raise SumoStartError(f"no free port for TraCI after {_PORT_TRIES} tries ({message})")


def _stopped(pid: int) -> bool:
    """Whether process `pid` is stopped (state T or t in /proc; False where there is none)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    state = stat.rsplit(")", 1)[-1].split()[:1]  # the name in parentheses may hold spaces
    return state in (["T"], ["t"])


def _error_line(err: Any, returncode: int) -> str:
    """SUMO's first error line in file `err`, else a description of its exit status."""
    err.seek(0)
    lines = err.read().decode(errors="replace").strip().splitlines()
    first = next((x for x in lines if x.startswith("Error")), "")
    if first:
        return first
    if returncode < 0:
        return f"SUMO died with signal {-returncode} loading the network"
    return lines[-1] if lines else f"SUMO exited with status {returncode}"


def _forget(conn: Any) -> None:
    """Drop `conn` from traci's connection table (close() skips it when SUMO died first)."""
    from traci import connection

    label = conn.getLabel()
    if connection.has(label):
        del connection._connections[label]


def sumo_command(
    net: str | Path,
    *,
    step_length: float,
    seed: int,
    time_to_teleport: float,
    lane_change_duration: float,
    collision_action: str,
) -> list[str]:
    """The command line (``["sumo", options...]``) of one SUMO run on network file `net`.

    step_length, time_to_teleport, lane_change_duration: seconds. collision_action: SUMO's
    ``--collision.action`` (`COLLISION_ACTIONS`), which each caller states: the scene
    recorder keeps SUMO's default "teleport" (a colliding vehicle jumps ahead; the scene's
    metadata counts the collision), the closed-loop env "none" (it scores contacts itself,
    and no vehicle may vanish around the ego).
    """
    if collision_action not in COLLISION_ACTIONS:
        raise ValueError(f"collision_action must be one of {COLLISION_ACTIONS}")
    return [
        "sumo",
        "--net-file",
        str(net),
        "--step-length",
        f"{step_length}",
        "--seed",
        str(int(seed)),
        "--time-to-teleport",
        f"{time_to_teleport:g}",
        "--lanechange.duration",
        f"{lane_change_duration:g}",
        "--collision.action",
        collision_action,
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--duration-log.disable",
        "true",
    ]


def start_sumo(
    interface: str, cmd: list[str], timeout_s: float = TRACI_TIMEOUT_S
) -> SumoConnection:
    """Start SUMO with command line `cmd` (``["sumo", options...]``) through `interface`;
    `timeout_s`: seconds a TraCI call may wait for the child (libsumo has no child)."""
    check_interface("interface", interface)
    if interface == "libsumo":
        return LibsumoConnection(cmd)
    return TraciConnection(cmd, timeout_s)


def libsumo_module() -> Any:
    try:
        import libsumo
    except ImportError:
        raise MissingDependencyError("SUMO's libsumo is missing: pip install libsumo") from None
    return libsumo


__all__ = [
    "COLLISION_ACTIONS",
    "MAX_TRACI_TIMEOUT_S",
    "SUMO_INTERFACES",
    "TRACI_TIMEOUT_S",
    "LibsumoConnection",
    "SumoConnection",
    "SumoStartError",
    "TraciConnection",
    "check_interface",
    "libsumo_module",
    "start_sumo",
    "sumo_command",
]
