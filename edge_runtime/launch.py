"""`edge-observer` commands as child processes: the one launcher of the demo, the loopback
network (`localnet`), the tests and the benchmarks.  A process is reached as a zenoh client
(retried while it comes up, and only while it lives) and stopped by its PID.

It lives in the runtime package because `edge-observer demo`, an installed command, runs
the daemon through it.
"""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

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
        from edge_runtime.zenoh_transport import ConfigError, open_client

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
