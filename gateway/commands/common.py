"""What several commands share: DBC/config options, opening the log, building the pipeline."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from gateway.config import load_config, strip_ranges
from gateway.contract import default_dbc_path, load_database
from gateway.errors import UsageError


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dbc", help="DBC file (default: the shipped dbc/apu.dbc)")
    parser.add_argument("--config", help="TOML configuration overriding the defaults (see gateway/data/*.toml)")


def load_inputs(args, forecast: bool = False, limits_required: bool = False):
    """(db, dbc_path, config): checked before anything touches a bus or a file. forecast: the command
    forecasts cycles to the limits (the pipeline's trend monitor, the fleet table), so a type file
    given as --config must hold the type's own [trend.limits] (gateway.trend.view.check_type_limits):
    without them the in-run forecast is off, said on stderr, and the diagnosis goes on
    (limits_required: exit 2 instead, for a command whose output is the forecast)."""
    dbc_path = Path(args.dbc) if getattr(args, "dbc", None) else default_dbc_path()
    db = load_database(dbc_path)
    cfg = load_config(getattr(args, "config", None))
    if forecast:
        from gateway.trend.view import check_type_limits
        try:
            check_type_limits(getattr(args, "config", None))
        except UsageError as exc:
            if limits_required:
                raise
            import sys
            cfg["trend"]["forecast"]["enabled"] = False
            print(f"apugw {getattr(args, 'command', '')}: warning: {exc}; the in-run forecast is off "
                  "(the diagnosis is not affected)", file=sys.stderr)
    return db, dbc_path, cfg


def default_log_path(prefix: str) -> Path:
    return Path("logs") / f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"


def open_log(path, dbc_path, cfg, metadata: dict):
    from gateway.recording import McapLog
    if path is None:
        return None
    p = Path(path)
    if p.suffix != ".mcap":
        raise UsageError(f"--log {p}: the log is an MCAP file; give a path ending in .mcap")
    return McapLog(p, dbc_path=dbc_path, metadata=metadata, config=strip_ranges(cfg))
