"""Bus access the way python-can's own tools do it.

`-i/--interface`, `-c/--channel`, `-b/--bitrate`, `--fd`, `--data-bitrate`; what
is not given comes from python-can's configuration (`~/.canrc`, `can.ini`,
`CAN_INTERFACE`/`CAN_CHANNEL`/`CAN_BITRATE` in the environment). Every python-can
interface works the same way: `virtual`, `socketcan`, `pcan`, `kvaser`, ...
"""

from __future__ import annotations

import argparse

import can

from gateway.errors import UsageError


def add_bus_arguments(parser: argparse.ArgumentParser, *, required: bool = False) -> None:
    g = parser.add_argument_group("CAN bus (python-can; defaults from python-can's config file and environment)")
    g.add_argument("-i", "--interface", help="python-can interface: virtual, socketcan, pcan, kvaser, vector, slcan, ...")
    g.add_argument("-c", "--channel", help="channel, e.g. vcan0, can0, PCAN_USBBUS1")
    g.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s (interfaces that set it)")
    g.add_argument("--fd", action="store_true", help="open the bus in CAN FD mode")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data phase bitrate in bit/s")
    g.add_argument("--bus-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="extra keyword argument for the interface (repeatable), e.g. --bus-arg receive_own_messages=True")


def _parse_value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def bus_kwargs(args: argparse.Namespace) -> dict:
    """The keyword arguments for `can.Bus` that the command line gives (the rest comes from python-can's config)."""
    kw: dict = {}
    if getattr(args, "interface", None):
        kw["interface"] = args.interface
    if getattr(args, "channel", None):
        kw["channel"] = args.channel
    if getattr(args, "bitrate", None):
        kw["bitrate"] = args.bitrate
    if getattr(args, "fd", False):
        kw["fd"] = True
    if getattr(args, "data_bitrate", None):
        kw["data_bitrate"] = args.data_bitrate
    for item in getattr(args, "bus_arg", []) or []:
        if "=" not in item:
            raise UsageError(f"--bus-arg {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        kw[k.strip()] = _parse_value(v.strip())
    return kw


def open_bus(**kwargs) -> can.BusABC:
    """`can.Bus(**kwargs)` with errors a user can act on (UsageError, exit code 2)."""
    iface = kwargs.get("interface")
    if iface is not None and iface not in can.interfaces.VALID_INTERFACES:
        raise UsageError(f"unknown interface {iface!r}; python-can knows: "
                         + ", ".join(sorted(can.interfaces.VALID_INTERFACES)))
    try:
        return can.Bus(**kwargs)
    except can.exceptions.CanInterfaceNotImplementedError as exc:
        raise UsageError(f"interface {iface!r} is not available here: {exc}") from exc
    except can.exceptions.CanInitializationError as exc:
        raise UsageError(f"cannot open the bus {kwargs}: {exc}") from exc
    except (OSError, ValueError, TypeError) as exc:
        raise UsageError(f"cannot open the bus {kwargs}: {exc}") from exc
    except NotImplementedError as exc:
        raise UsageError(f"cannot open the bus {kwargs}: {exc}") from exc
