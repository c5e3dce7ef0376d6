"""`apugw play FILE`: replay recorded CAN traffic onto a bus with accurate timing."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gateway.bus import add_bus_arguments, bus_kwargs, open_bus
from sim.player import (SUFFIXES, FrameSelection, PlaybackSchedule, parse_can_id, parse_channel_map, play)

MAX_PROBLEMS_SHOWN = 20


class PlayCommand:
    help = "replay a recording (.mcap .log .asc .blf .trc .csv) onto a CAN bus with accurate timing"
    description = """\
Replay recorded CAN traffic onto any python-can bus, like can-utils' canplayer and
python-can's can.player, on an absolute schedule: frame k is due at
start + (t_k - t_0 - cut) / speed, met by sleeping to 0.5 ms before it and then
busy-waiting on time.perf_counter, so waiting errors never accumulate. When done it
prints its lateness against that schedule (p50, p99, max) and what it played.

By default only frames recorded as received are played from an .mcap (the
gateway's own tx frames stay out; --all puts them in); other formats play every
frame. A line that cannot be parsed is named (file:line) and skipped.

examples:
  apugw play logs/demo.mcap -i socketcan -c vcan0
  apugw play run.log -i virtual -c test --speed 10 --skip 1
  apugw play two-buses.asc -i socketcan --map 0=vcan0 --map 1=vcan1
  apugw play run.blf -i socketcan -c vcan0 --id 140 --id 141 --loop 0
"""

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("file", metavar="FILE", help="recording: " + " ".join(SUFFIXES))
        add_bus_arguments(parser)
        parser.add_argument("--speed", type=float, default=1.0, metavar="X",
                            help="playback speed factor (2 = twice as fast; default 1)")
        parser.add_argument("--loop", type=int, default=1, metavar="N",
                            help="play the file N times (0 = until interrupted; default 1)")
        parser.add_argument("--skip", type=float, default=None, metavar="S",
                            help="cut recorded gaps longer than S seconds to S")
        parser.add_argument("--id", action="append", default=[], metavar="HEX",
                            help="play only this CAN id (hex; repeatable, or comma separated)")
        parser.add_argument("--exclude-id", action="append", default=[], metavar="HEX",
                            help="never play this CAN id (hex; repeatable, or comma separated)")
        parser.add_argument("--map", action="append", default=[], metavar="SRC=DST",
                            help="play frames recorded on channel SRC onto bus channel DST (repeatable); "
                                 "with --map, channels not mapped are not played")
        parser.add_argument("--all", action="store_true",
                            help="also play frames recorded as transmitted (tx) in an .mcap")
        parser.add_argument("-q", "--quiet", action="store_true", help="do not list unreadable lines one by one (the summary still counts them)")

    def run(self, args: argparse.Namespace) -> int:
        path = Path(args.file)
        ids = _ids(args.id)
        selection = FrameSelection(
            rx_only=(not args.all) and path.suffix.lower() == ".mcap",
            ids=frozenset(ids) if ids else None,
            exclude_ids=frozenset(_ids(args.exclude_id)),
            channel_map=parse_channel_map(args.map) if args.map else None,
        )
        schedule = PlaybackSchedule(speed=args.speed, skip=args.skip)
        base = bus_kwargs(args)

        def bus_for(dst: str | None):
            kw = dict(base)
            if dst is not None:
                kw["channel"] = dst
            return open_bus(**kw)

        shown = [0]

        def problem(pr) -> None:
            shown[0] += 1
            if shown[0] <= MAX_PROBLEMS_SHOWN and not args.quiet:
                where = f"{pr.file}:{pr.line}" if pr.line is not None else (
                    f"{pr.file} at byte {pr.offset}" if getattr(pr, "offset", None) is not None else str(pr.file))
                text = f": {pr.text!r}" if pr.text else ""
                print(f"apugw play: {where}: skipped: {pr.reason}{text}", file=sys.stderr)

        def send_error(msg, exc) -> None:
            print(f"apugw play: send failed for id 0x{msg.arbitration_id:X}: {exc}", file=sys.stderr)

        res = play(path, bus_for, selection, schedule, loops=args.loop, on_problem=problem,
                   on_send_error=send_error)
        if shown[0] > MAX_PROBLEMS_SHOWN and not args.quiet:
            print(f"apugw play: ... {shown[0] - MAX_PROBLEMS_SHOWN} more unreadable lines", file=sys.stderr)
        if selection.channel_map:
            missing = sorted(set(selection.channel_map) - res.channels_seen)
            if missing:
                print(f"apugw play: --map source channel(s) {', '.join(missing)} not in {path} "
                      f"(recorded channels: {', '.join(sorted(res.channels_seen))})", file=sys.stderr)
        sk = res.skipped
        extra = []
        if res.cut_s:
            extra.append(f"{res.cut_s:.3f} s of gaps cut")
        if res.backwards:
            extra.append(f"{res.backwards} timestamps ran backwards")
        print(f"played {res.sent} of {res.read} frames from {path} in {res.wall_s:.3f} s "
              f"({res.passes} pass{'es' if res.passes != 1 else ''}{', interrupted' if res.interrupted else ''}); "
              f"not played: {sk['tx']} tx, {sk['id']} by id, {sk['channel']} by channel; "
              f"{len(res.problems)} unreadable lines; {res.send_errors} send errors"
              + (f"; {', '.join(extra)}" if extra else ""))
        print(res.lateness.text())
        if res.sent == 0 and res.read > 0 and not res.interrupted:
            print("apugw play: nothing matched the filters", file=sys.stderr)
        if res.send_errors:
            return 1
        return 130 if res.interrupted else 0


def _ids(items: list[str]) -> list[int]:
    out = []
    for item in items:
        for part in item.split(","):
            if part.strip():
                out.append(parse_can_id(part))
    return out
