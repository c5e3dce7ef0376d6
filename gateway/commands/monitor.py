"""`apugw monitor -i IFACE -c CHANNEL`: a live terminal view of the APU and the gateway, from the bus alone."""

from __future__ import annotations

import sys

from gateway.bus import add_bus_arguments, bus_kwargs, open_bus
from gateway.errors import UsageError


class MonitorCommand:
    help = "live terminal view of the APU parameters, posteriors, health, fault codes and frame rates on a bus"
    description = """\
Listens on a bus and shows, decoded through the DBC from the frames alone (it works
against any gateway on the bus, this one or another): the APU parameters (ECU frames),
the gateway's health state and MAP hypothesis, the fault posteriors as bars, the EKF
estimates, the active J1939 DM1 fault codes (single frame and BAM multi-packet), the
previously active DM2 codes of any DM2 answer seen (request one: cansend vcan0 18EAFFF9#CBFE00), frame
counts and rates per message, and errors (E2E CRC, rolling counters, DLC, unknown ids).

Full screen (curses) when stdout is a terminal, `q` quits; otherwise a plain snapshot
every second; with --once S a single snapshot after listening S seconds.

examples:
  apugw monitor -i socketcan -c vcan0
  apugw monitor -i socketcan -c can0 --once 5 > snapshot.txt
"""

    def add_arguments(self, parser):
        add_bus_arguments(parser)
        parser.add_argument("--dbc", help="DBC file (default: the shipped dbc/apu.dbc, or $APUGW_DBC)")
        parser.add_argument("--once", type=float, metavar="SECONDS",
                            help="listen SECONDS, print one plain snapshot, exit")
        parser.add_argument("--interval", type=float, default=1.0,
                            help="seconds between plain snapshots when stdout is not a terminal (default 1)")
        parser.add_argument("--plain", action="store_true", help="plain snapshots even on a terminal")

    def run(self, args) -> int:
        from gateway.contract import load_database
        from gateway.monitor import MonitorState
        from gateway.monitor import shell

        if args.once is not None and not args.once > 0:
            raise UsageError(f"--once {args.once}: give a listening time in seconds > 0, e.g. --once 5")
        if not args.interval > 0:
            raise UsageError(f"--interval {args.interval}: give seconds > 0")
        db = load_database(args.dbc)
        kw = bus_kwargs(args)
        bus = open_bus(**kw)
        state = MonitorState(db, channel=str(kw.get("channel") or getattr(bus, "channel_info", "") or ""))
        try:
            if args.once is not None:
                shell.run_once(bus, state, args.once)
            elif sys.stdout.isatty() and not args.plain:
                shell.run_curses(bus, state)
            else:
                shell.run_plain(bus, state, args.interval)
        except KeyboardInterrupt:
            pass  # the normal way to stop a monitor
        finally:
            bus.shutdown()
        return 0
