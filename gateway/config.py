"""Configuration in TOML: defaults that work, every key named and checked.

The defaults are the files `gateway/data/*.toml` (one per area, each key with a
comment saying what it is and its unit). A user's file (`--config FILE`) overrides
any of them; a key that no default file has, a value of the wrong type, or a
value outside its range is a UsageError naming the file and the key, raised before
anything touches the bus.

Ranges: a default key `foo` may be accompanied in the same table by
`foo_range = [lo, hi]` (inclusive; applies to every element of a list), which is
checked and not itself overridable.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

from gateway.errors import UsageError

_DATA = Path(__file__).resolve().parent / "data"

# Lists whose length is the user's to choose (every other list must have the default's length:
# its entries are per channel, per state or per hypothesis).
VARIABLE_LENGTH = {"model.start_curve", "reference.start_mean", "reference.start_sigma", "reference.start_tau_mean", "reference.start_ambient",
                   "reference.start_tau_sigma"}


def _merge_into(base: dict, extra: dict) -> None:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge_into(base[k], v)
        else:
            base[k] = v


def defaults() -> dict[str, Any]:
    """All default tables, merged from gateway/data/*.toml (sorted by file name)."""
    merged: dict[str, Any] = {}
    for f in sorted(_DATA.glob("*.toml")):
        with f.open("rb") as fh:
            _merge_into(merged, tomllib.load(fh))
    return merged


def _check(defaults_t: dict, user_t: dict, where: str, path: str) -> None:
    for key, value in user_t.items():
        dotted = f"{path}.{key}" if path else key
        if key.endswith("_range") or key not in defaults_t:
            known = ", ".join(sorted(k for k in defaults_t if not k.endswith("_range")))
            raise UsageError(f"{where}: unknown key '{dotted}' (known here: {known})")
        dv = defaults_t[key]
        if isinstance(dv, dict):
            if not isinstance(value, dict):
                raise UsageError(f"{where}: '{dotted}' must be a table")
            _check(dv, value, where, dotted)
            continue
        _check_value(dv, value, defaults_t.get(f"{key}_range"), where, dotted)


def _check_value(default, value, rng, where: str, dotted: str) -> None:
    def kind(v):
        if isinstance(v, bool):
            return "bool"
        if isinstance(v, (int, float)):
            return "number"
        if isinstance(v, str):
            return "string"
        if isinstance(v, list):
            return "list"
        return type(v).__name__

    if kind(default) != kind(value):
        raise UsageError(f"{where}: '{dotted}' = {value!r} must be a {kind(default)} like the default {default!r}")
    if isinstance(default, list) and default and isinstance(value, list):
        if len(value) != len(default) and dotted not in VARIABLE_LENGTH:
            raise UsageError(f"{where}: '{dotted}' = {value!r} must have {len(default)} entries, like the default")
        if not value and dotted in VARIABLE_LENGTH:
            raise UsageError(f"{where}: '{dotted}' must not be empty")
    if rng is not None:
        items = value if isinstance(value, list) else [value]
        flat = []
        for it in items:
            flat.extend(it if isinstance(it, list) else [it])
        lo, hi = rng
        for it in flat:
            if not isinstance(it, (int, float)) or isinstance(it, bool) or not (lo <= it <= hi):
                raise UsageError(f"{where}: '{dotted}' = {value!r} is outside its range [{lo}, {hi}]")


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict[str, Any]:
    """Defaults, overridden by the TOML file at `path` and then by `overrides` (both checked)."""
    cfg = defaults()
    layers = []
    if path is not None:
        p = Path(path)
        try:
            with p.open("rb") as fh:
                layers.append((str(p), tomllib.load(fh)))
        except FileNotFoundError:
            raise UsageError(f"{p}: config file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise UsageError(f"{p}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise UsageError(f"{p}: cannot read config: {exc}") from None
    if overrides:
        layers.append(("overrides", overrides))
    for where, layer in layers:
        _check(cfg, layer, where, "")
        _merge_into(cfg, copy.deepcopy(layer))
    return cfg


def strip_ranges(cfg: dict) -> dict:
    """The configuration without its `*_range` entries (for metadata and printing)."""
    out = {}
    for k, v in cfg.items():
        if k.endswith("_range"):
            continue
        out[k] = strip_ranges(v) if isinstance(v, dict) else v
    return out
