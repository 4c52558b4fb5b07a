"""`edge-observer` commands as child processes: the one launcher of the demo, the loopback
network (`localnet`), the tests and the benchmarks.  A process is reached as a zenoh client
(retried while it comes up, and only while it lives) and stopped by its PID.

It lives in the runtime package because `edge-observer demo`, an installed command, runs
the daemon through it.
"""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

from edge_runtime.wire.zenoh_transport import ConfigError, open_client

CLI = [sys.executable, "-m", "edge_runtime.cli"]


def free_port() -> int:
    """A TCP port free on loopback now (for a `tcp/127.0.0.1:PORT` endpoint)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def loopback_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


class Process:
    """`edge-observer ARGS...` (or `argv + ARGS`) as a child.  `stderr`: subprocess.DEVNULL
    (default) or PIPE (then `.stderr_text()` after it ended); `env`: its environment (default:
    this process's); `stdout`: inherited by default."""

    def __init__(self, *args: str, argv: list[str] | None = None, cwd=None, stderr=subprocess.DEVNULL, env=None,
                 stdout=None):
        self.proc = subprocess.Popen((argv or CLI) + list(args), cwd=cwd, stderr=stderr, text=True, env=env,
                                     stdout=stdout)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def client(self, endpoint: str, timeout: float = 30.0, open_one=None):
        """A client of the zenoh node this process listens on, retried while it comes up.
        `open_one(endpoint)`: how to open one try (default: a plain client transport);
        ConnectionError when the process ended or `timeout` passed first."""

        deadline = time.time() + timeout
        while True:
            try:
                return open_one(endpoint) if open_one else open_client(endpoint, timeout=0.2)
            except (ConfigError, Exception) as e:  # noqa: BLE001 - zenoh raises its own ZError
                if not self.alive():
                    raise ConnectionError(f"the process ended (exit {self.proc.returncode}) before "
                                          f"{endpoint} answered: {self.stderr_text()[-300:]}") from None
                if time.time() > deadline:
                    raise ConnectionError(f"nothing answers on {endpoint} ({str(e).splitlines()[0][:120]})") from None
                time.sleep(0.1)

    def send_signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def wait(self, timeout: float | None = None) -> int:
        return self.proc.wait(timeout)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Signal it (SIGTERM by default) and wait; killed (and TimeoutExpired raised) when it
        does not exit in time.  The exit status."""
        if self.alive():
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            raise

    def stderr_text(self) -> str:
        if self.proc.stderr is None or self.alive():
            return ""
        return self.proc.stderr.read()



class Daemon(Process):
    """An `edge-observer run` child started by `daemon()`: a Process with its `endpoint`,
    `daemon_id`, `transport` (a zenoh client of it through that endpoint, open until `stop`;
    None when not waited for) and `status()` (None when it does not answer)."""

    def __init__(self, args: list[str], endpoint: str, daemon_id: str, prefix: str, **process_kw):
        super().__init__(*args, **process_kw)
        self.endpoint, self.daemon_id, self.prefix, self.transport = endpoint, daemon_id, prefix, None

    def status(self, timeout: float = 2.0) -> dict | None:
        for _, payload in self.transport.get(f"{self.prefix}/@status/{self.daemon_id}", timeout=timeout):
            return json.loads(payload)
        return None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Close the transport, then stop the process by its PID (`Process.stop`): its exit status."""
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        return super().stop(sig, timeout)

    def __enter__(self) -> "Daemon":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def daemon(model: str | None, *flags: str, daemon_id: str = "d", endpoint: str | None = None, connect: bool = False,
           prefix: str = "edge-observer", wait: bool = True, timeout: float = 30.0, open_one=None,
           **process_kw) -> Daemon:
    """`edge-observer run [--model MODEL] -l ENDPOINT --id ID FLAGS...` as a child, returned once
    its status answers: the one way the demo, the loopback network, the benchmarks and the tests
    start a daemon.  `endpoint`: default a free loopback one; `connect`: `-e ENDPOINT` (a daemon
    behind a router: the client goes through the router) instead of `-l`; `model` None: FLAGS
    say it (`--model-dir`, `--config`); `wait` False: return at once, no client (a cluster
    member that settles later, one that must be refused); `open_one`: how `transport` is opened
    (`Process.client`); `process_kw`: `Process`'s (`stderr`, `env`, `cwd`, `argv`).
    ConnectionError (with the end of its stderr, when piped) when it ends or `timeout` passes
    first; it is stopped then."""
    endpoint = endpoint or loopback_endpoint()
    args = ["run", *(["--model", str(model)] if model is not None else []),
            "-e" if connect else "-l", endpoint, "--id", daemon_id, *flags]
    started = Daemon(args, endpoint, daemon_id, prefix, **process_kw)
    if not wait:
        return started
    try:
        started.transport = started.client(endpoint, timeout, open_one)
        deadline = time.time() + timeout
        while started.status(timeout=1.0) is None:  # listening, not yet serving its status
            if not started.alive() or time.time() > deadline:
                raise ConnectionError(f"daemon {daemon_id} did not serve its status")
            time.sleep(0.1)
        return started
    except ConnectionError as e:
        code = started.stop(signal.SIGKILL) if started.alive() else started.proc.returncode
        raise ConnectionError(f"{e} (exit {code}): {started.stderr_text()[-300:]}") from None
