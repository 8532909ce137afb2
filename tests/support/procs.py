"""Start and stop hyloc processes the way a user would, on a private loopback port per test."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def wait_until(cond: Callable[[], bool], timeout: float = 5.0, step_s: float = 0.02) -> bool:
    """Poll cond every step_s until it holds (True) or timeout seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mib(pid: int) -> float | None:
    """Resident memory of process `pid` in MiB (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class Proc:
    """A child process whose stdout+stderr lines are collected by a reader thread."""

    def __init__(self, args: Sequence[str], *, env: dict[str, str] | None = None, name: str = "") -> None:
        full_env = dict(os.environ)
        full_env.update({"PYTHONUNBUFFERED": "1", "HYLOC_LOG": full_env.get("HYLOC_LOG", "INFO")})
        full_env.update(env or {})
        self.name = name or args[0]
        self.args = list(args)
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self.p = subprocess.Popen(self.args, cwd=REPO, env=full_env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, bufsize=1)
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def wait_for(self, text: str, timeout: float = 20.0) -> str:
        """Block until a line containing `text` appears; AssertionError with the output if not."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if text in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (self.p.poll() is not None and not self._t.is_alive()):
                    raise AssertionError(f"{self.name}: no line with {text!r} in {timeout} s; output:\n"
                                         + "\n".join(self.lines[-40:]))
                self._cv.wait(min(left, 0.1))

    def output(self) -> str:
        with self._cv:
            return "\n".join(self.lines)

    def send(self, sig: int) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        """Send `sig` and wait; kills after `timeout`. Returns the exit code."""
        self.send(sig)
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(5)
            raise AssertionError(f"{self.name} did not exit within {timeout} s of {sig}; output:\n"
                                 + self.output()) from None
        finally:
            self._t.join(2)

    def wait(self, timeout: float = 60.0) -> int:
        try:
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            raise AssertionError(f"{self.name} still running after {timeout} s; output:\n"
                                 + self.output()) from None
        self._t.join(2)
        return rc

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)


def hyloc(*args: str, port: int, env: dict[str, str] | None = None, name: str = "") -> Proc:
    """`python -m services.cli <args>` connected to the test's router port."""
    e = {"HYLOC_CONNECT": f"tcp/127.0.0.1:{port}"}
    e.update(env or {})
    return Proc([sys.executable, "-m", "services.cli", *args], env=e, name=name or f"hyloc {args[0]}")


def router(port: int) -> Proc:
    # HYLOC_CONNECT emptied: the router listens, it does not connect to itself
    p = hyloc("router", "--listen", f"tcp/127.0.0.1:{port}", port=port, env={"HYLOC_CONNECT": ""}, name="router")
    p.wait_for("router: listening")
    return p
