"""Shared test plumbing: the `vcan` marker, and generic fixtures every area may use.

Keep this file generic: area-specific fixtures belong in the area's own test files.

The `vcan` marker
-----------------
A test marked `@pytest.mark.vcan` needs a real SocketCAN `vcan0`. pyproject's
`addopts = "-m 'not vcan'"` leaves them out of the plain `python -m pytest`;
`python -m pytest -m vcan` selects them. Where vcan0 is missing they are skipped
with the reason and what to do; in CI (`CI=true` and `APUGW_VCAN_REQUIRED=1`,
which `.ci/run` sets for its vcan run) a missing vcan0 is a failure instead, and
a vcan run in which no vcan test passed ends with a non-zero exit status, so a
CI that silently skipped every vcan test cannot look green.

Fixtures
--------
tmp_dir           a fresh temporary directory (pathlib.Path; pytest's tmp_path)
dbc_path          the project's DBC, dbc/apu.dbc
virtual_channel   a python-can `virtual` channel name unique to the test (no cross-talk)
can_utils         can-utils as subprocesses with timeouts: candump (-L to a file, in the
                  background), cansend, canplayer, cangen / background(cmd) (stopped at the
                  end of the test), link(iface, "up"|"down"), receivers(iface) (sockets bound
                  to it, to wait for a process), and run(cmd) for anything else
vcan_channel      "vcan0", after checking it exists (skip / fail as above)
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import pytest

REPO = Path(__file__).resolve().parent.parent
VCAN_IFACE = os.environ.get("APUGW_VCAN_IFACE", "vcan0")


# ----------------------------------------------------------------------------- vcan marker

def vcan_problem(iface: str = VCAN_IFACE) -> str | None:
    """None when SocketCAN interface `iface` is usable here, else why it is not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no SocketCAN (socket(AF_CAN) failed: {exc})"
    try:
        s.bind((iface,))
    except OSError as exc:
        return f"cannot bind to {iface} ({exc})"
    finally:
        s.close()
    return None


def vcan_required() -> bool:
    """CI demands the vcan tests run: a missing vcan0 is then a failure, not a skip."""
    return os.environ.get("CI", "").lower() == "true" and os.environ.get("APUGW_VCAN_REQUIRED") == "1"


_HOW = ("run them through ../shared/vcan/vcan-uml.sh python -m pytest -m vcan -q, or create it: "
        "sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0")


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan") is None:
        return
    problem = vcan_problem()
    if problem is None:
        return
    reason = f"needs SocketCAN {VCAN_IFACE}: {problem}; {_HOW}"
    if vcan_required():
        pytest.fail(f"CI requires the vcan tests to run: {reason}", pytrace=False)
    pytest.skip(reason)


_vcan_outcomes = {"passed": 0, "failed": 0, "skipped": 0}


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if "vcan" not in report.keywords:
        return
    if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
        _vcan_outcomes[report.outcome] = _vcan_outcomes.get(report.outcome, 0) + 1


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    # In CI's vcan run, "everything skipped" or "nothing collected" must not count as success.
    if vcan_required() and session.config.getoption("markexpr", "") == "vcan":
        if _vcan_outcomes["passed"] == 0 and session.exitstatus == 0:
            session.exitstatus = 1
        if _vcan_outcomes["passed"] == 0:
            sys.stderr.write(f"\nvcan run: no vcan test passed ({_vcan_outcomes}); CI counts this as a failure\n")


# ----------------------------------------------------------------------------- generic fixtures

@pytest.fixture
def tmp_dir(tmp_path: Path) -> Path:
    """A fresh temporary directory for the test (removed by pytest in due course)."""
    return tmp_path


@pytest.fixture(scope="session")
def dbc_path() -> Path:
    """The project's DBC (the wire contract)."""
    p = REPO / "dbc" / "apu.dbc"
    assert p.is_file(), f"{p} missing"
    return p


@pytest.fixture
def virtual_channel(request: pytest.FixtureRequest) -> str:
    """A python-can `virtual` channel name nobody else uses (tests may run in one process)."""
    safe = "".join(c if c.isalnum() else "_" for c in request.node.name)[:40]
    return f"test_{safe}_{uuid.uuid4().hex[:8]}"


@pytest.fixture
def vcan_channel() -> str:
    """The SocketCAN interface of the vcan tests (checked by the marker logic above)."""
    problem = vcan_problem()
    if problem is not None:
        reason = f"needs SocketCAN {VCAN_IFACE}: {problem}; {_HOW}"
        if vcan_required():
            pytest.fail(reason, pytrace=False)
        pytest.skip(reason)
    return VCAN_IFACE


# ----------------------------------------------------------------------------- can-utils

def _can_receivers(iface: str) -> int | None:
    """Number of raw receivers on `iface` from /proc/net/can/rcvlist_all (None if unavailable)."""
    try:
        text = Path("/proc/net/can/rcvlist_all").read_text()
    except OSError:
        return None
    return sum(1 for line in text.splitlines() if line.split()[:1] == [iface] and line.rstrip().endswith("raw"))


@dataclass
class Candump:
    """A `candump -L IFACE` running in the background, writing to `path`."""

    proc: subprocess.Popen
    path: Path
    lines: list[str] = field(default_factory=list)

    def stop(self, timeout: float = 10.0) -> list[str]:
        """Stop candump (SIGINT, as a user would), wait, return the lines it wrote."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self.lines = [ln for ln in self.path.read_text().splitlines() if ln.strip()]
        return self.lines


class CanUtils:
    """can-utils (candump, cansend, canplayer) as subprocesses with timeouts."""

    def __init__(self) -> None:
        self._dumps: list[Candump] = []
        self._procs: list[subprocess.Popen] = []

    @staticmethod
    def receivers(iface: str) -> int | None:
        """How many sockets listen on `iface` now (to wait for a process to bind); None if unknown."""
        return _can_receivers(iface)

    @staticmethod
    def require(*tools: str) -> None:
        missing = [t for t in tools if shutil.which(t) is None]
        if missing:
            msg = f"can-utils missing: {', '.join(missing)} (apt-get install can-utils)"
            if vcan_required():
                pytest.fail(msg, pytrace=False)
            pytest.skip(msg)

    def run(self, cmd: Sequence[str], timeout: float = 30.0, input: str | None = None,
            check: bool = True) -> subprocess.CompletedProcess:
        """Run a command, capture its output as text; fail the test clearly on time-out or error."""
        try:
            cp = subprocess.run(list(cmd), input=input, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            pytest.fail(f"{' '.join(cmd)}: timed out after {timeout} s; output so far: {exc.stdout!r}")
        if check and cp.returncode != 0:
            pytest.fail(f"{' '.join(cmd)}: exit {cp.returncode}\nstdout: {cp.stdout}\nstderr: {cp.stderr}")
        return cp

    def candump(self, iface: str, path: Path, extra: Sequence[str] = (), ready_timeout: float = 5.0) -> Candump:
        """Start `candump -L [extra] IFACE > path` and return once it listens on the interface."""
        self.require("candump")
        before = _can_receivers(iface)
        out = open(path, "w")
        proc = subprocess.Popen(["candump", "-L", *extra, iface], stdout=out, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL)
        out.close()
        dump = Candump(proc, Path(path))
        self._dumps.append(dump)
        deadline = time.monotonic() + ready_timeout
        while True:
            if proc.poll() is not None:
                pytest.fail(f"candump {iface} exited at once ({proc.returncode}): {proc.stderr.read().decode()}")
            now = _can_receivers(iface)
            if before is None or now is None:
                time.sleep(0.5)  # no /proc/net/can: give it time to bind
                break
            if now > before or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        return dump

    def cansend(self, iface: str, frame: str, timeout: float = 10.0) -> None:
        """`cansend IFACE 123#DEADBEEF`."""
        self.require("cansend")
        self.run(["cansend", iface, frame], timeout=timeout)

    def canplayer(self, args: Sequence[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
        """`canplayer ARGS...` (e.g. ["-I", "file.log", "vcan0=vcan0"])."""
        self.require("canplayer")
        return self.run(["canplayer", *args], timeout=timeout)

    def background(self, cmd: Sequence[str], stdout_path: Path | None = None) -> subprocess.Popen:
        """Start a long-running tool (cangen, canplayer -l i, ...); stopped (SIGINT) when the test ends."""
        self.require(cmd[0])
        out = open(stdout_path, "w") if stdout_path else subprocess.DEVNULL
        proc = subprocess.Popen(list(cmd), stdout=out, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
        if stdout_path:
            out.close()
        self._procs.append(proc)
        return proc

    def cangen(self, iface: str, args: Sequence[str] = ("-g", "1"), count: int | None = None) -> subprocess.Popen:
        """`cangen IFACE ARGS` in the background (e.g. ["-g", "0.125", "-I", "7A0"] for 8,000 frames/s)."""
        extra = ["-n", str(count)] if count is not None else []
        return self.background(["cangen", iface, *args, *extra])

    def link(self, iface: str, state: str, timeout: float = 10.0) -> None:
        """`ip link set IFACE up|down` (root; inside the UML guest we are root)."""
        assert state in ("up", "down")
        self.run(["ip", "link", "set", iface, state], timeout=timeout)

    def close(self) -> None:
        for p in self._procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        for d in self._dumps:
            if d.proc.poll() is None:
                with contextlib.suppress(Exception):
                    d.stop(timeout=5)


@pytest.fixture
def can_utils() -> Iterator[CanUtils]:
    cu = CanUtils()
    try:
        yield cu
    finally:
        cu.close()


@pytest.fixture
def tiny_disk(tmp_path):
    """A 64 KiB tmpfs (a disk that fills up mid-run); skipped where mounting is not allowed."""
    mnt = tmp_path / f"tiny-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)
