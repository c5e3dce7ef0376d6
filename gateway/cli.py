"""`apugw`: a thin layer of subcommands over the library.

Each subcommand is a plugin registered under the entry point group
`apugw.commands` (see pyproject.toml), the way python-can finds its interfaces:
an object with `name`, `help`, `add_arguments(parser)` and `run(args) -> int`.
That keeps `gateway/` free of imports of `sim/` while `apugw demo`, `apugw sim`,
`apugw play` and `apugw evaluate` (which need the bench ECU) live beside it.

Exit codes: 0 done, 1 runtime failure, 2 bad usage or input (UsageError),
130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from typing import Protocol, Sequence

from gateway import __version__
from gateway.errors import UsageError


class Command(Protocol):
    help: str

    def add_arguments(self, parser: argparse.ArgumentParser) -> None: ...

    def run(self, args: argparse.Namespace) -> int: ...


def _commands() -> dict[str, object]:
    found = {}
    for ep in sorted(entry_points(group="apugw.commands"), key=lambda e: e.name):
        try:
            found[ep.name] = ep.load()()
        except Exception as exc:  # a broken plugin must not take the other commands down
            found[ep.name] = _Broken(ep.value, exc)
    return found


class _Broken:
    def __init__(self, target: str, exc: Exception):
        self.help = f"(unavailable: {target}: {exc})"
        self._exc = exc

    def add_arguments(self, parser):
        pass

    def run(self, args):
        raise UsageError(self.help)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="apugw",
        description="CAN-bus gateway for gas turbine APUs: decodes the ECU's frames through the DBC, "
                    "estimates the engine state (EKF), diagnoses faults (recursive Bayesian classifier), "
                    "puts health and J1939 DM1 fault-code frames back on the bus, and records everything to MCAP.",
    )
    parser.add_argument("--version", action="version", version=f"apu-gateway {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, cmd in _commands().items():
        p = sub.add_parser(name, help=cmd.help, description=getattr(cmd, "description", cmd.help),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UsageError as exc:
        print(f"apugw {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"apugw {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
