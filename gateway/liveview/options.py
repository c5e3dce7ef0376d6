"""The commands' side of the live view: `--foxglove [HOST:]PORT`, `--foxglove-tls`, `--speed`, opening it."""

from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from gateway.errors import UsageError
from gateway.liveview.server import DEFAULT_HOST, DEFAULT_PORT, EXTRA

_ADDRESS = re.compile(r"^(?:(?P<host>\[[^\]]+\]|[^:\[\]]*):)?(?P<port>\d+)$")


def add_foxglove_arguments(parser: argparse.ArgumentParser, *, pacing: bool = False) -> None:
    """The live-view options; `pacing` adds --speed (and --foxglove-wait) for a replay or the demo."""
    g = parser.add_argument_group(f"live view in Foxglove (needs pip install '{EXTRA}')")
    g.add_argument("--foxglove", nargs="?", const=f"{DEFAULT_HOST}:{DEFAULT_PORT}", metavar="[HOST:]PORT",
                   help=f"serve every channel live over Foxglove's WebSocket protocol (default "
                        f"{DEFAULT_HOST}:{DEFAULT_PORT}; port 0: any free port; read-only)")
    g.add_argument("--foxglove-tls", nargs=2, metavar=("CERT", "KEY"),
                   help="serve wss:// with this PEM certificate and PKCS#8 PEM key")
    if pacing:
        g.add_argument("--speed", type=_nonnegative("--speed"), metavar="X",
                       help="pace at X times recorded time (default with --foxglove: 1; 0: as fast as the CPU "
                            "allows; without --foxglove: unpaced)")
        g.add_argument("--foxglove-wait", type=_nonnegative("--foxglove-wait"), metavar="S",
                       help="with --foxglove: wait up to S s for a client to subscribe before starting")


def _nonnegative(opt: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{opt} {text!r}: not a number") from None
        if not math.isfinite(v) or v < 0:
            raise argparse.ArgumentTypeError(f"{opt} {text!r}: must be a finite number >= 0")
        return v
    return conv


def parse_address(text: str) -> tuple[str, int]:
    """"8765" -> (127.0.0.1, 8765); "0.0.0.0:8765", "[::1]:8765", "localhost:0" -> (host, port)."""
    m = _ADDRESS.match(text.strip())
    if m is None or not 0 <= int(m.group("port")) <= 65535:
        raise UsageError(f"--foxglove {text!r}: give [HOST:]PORT, e.g. 8765 or 127.0.0.1:8765 (port 0-65535)")
    host = (m.group("host") or DEFAULT_HOST).strip("[]") or DEFAULT_HOST
    return host, int(m.group("port"))


def pace(args) -> float | None:
    """Frames per recorded second's pacing factor: None = as fast as the CPU allows."""
    speed = getattr(args, "speed", None)
    if speed is None:
        speed = 1.0 if getattr(args, "realtime", False) or getattr(args, "foxglove", None) else 0.0
    return speed or None


@dataclass
class LiveView:
    server: object   # LiveViewServer
    sink: object     # FoxgloveSink

    def stats(self) -> dict:
        """The serving counts for /gateway/stats."""
        return asdict(self.server.counts)

    def startup_line(self) -> str:
        app = self.server.app_url()
        return (f"Foxglove live view: {self.server.url} (in Foxglove: Open connection > Foxglove WebSocket"
                + (f"; or {app}" if app else "") + ")")

    def stop(self) -> None:
        if not self.server.stop():
            print("apugw: a Foxglove client did not take the server's close (it stopped reading); "
                  "its connection ends with the process", file=sys.stderr)


def open_live_view(args, db) -> LiveView | None:
    """The live view `args` ask for (None without --foxglove); UsageError (exit 2) for what is wrong."""
    address = getattr(args, "foxglove", None)
    tls_paths = getattr(args, "foxglove_tls", None)
    if address is None:
        if tls_paths:
            raise UsageError("--foxglove-tls: only with --foxglove [HOST:]PORT")
        if getattr(args, "foxglove_wait", None) is not None:
            raise UsageError("--foxglove-wait: only with --foxglove [HOST:]PORT")
        return None
    host, port = parse_address(address)
    tls = None
    if tls_paths:
        tls = tuple(_read_pem(p, what) for p, what in zip(tls_paths, ("certificate", "key")))
    from gateway.liveview.server import LiveViewServer, SdkMissing
    try:
        server = LiveViewServer(host, port, tls=tls)
    except SdkMissing as exc:
        raise UsageError(str(exc)) from None
    except Exception as exc:  # the SDK's own error: port in use, bad host, a certificate it rejects
        raise UsageError(f"--foxglove {address}: cannot serve on {host}:{port}: {exc}") from None
    try:
        from gateway.liveview.sink import FoxgloveSink
        return LiveView(server, FoxgloveSink(server, db))
    except BaseException:
        server.stop()
        raise


def _read_pem(path: str, what: str) -> bytes:
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise UsageError(f"--foxglove-tls {path}: cannot read the {what}: {exc.strerror or exc}") from None
    if b"-----BEGIN" not in data:
        raise UsageError(f"--foxglove-tls {path}: the {what} is not PEM (no -----BEGIN line)")
    return data
