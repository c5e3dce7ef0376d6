"""JSON text of the pipeline's per-step records, from templates prepared once per topic.

Four records are logged at every estimator step (/apu/measurement, /apu/estimate,
/apu/innovation, /apu/posterior). Building a dict for each and handing it to
``json.dumps`` costs more than the values' float formatting itself, so the text is
made here directly: the keys, braces and commas of a record are fixed, only the
numbers change, so each record is one ``%`` format of a template with its values.

Two ways to turn the numbers into text, the same record either way:

- the standard library's (``stdlib``): ``float.__repr__`` through ``%r``, the text is then
  exactly what :func:`gateway.recording.writer.dumps` gives for the record's dict (tests
  check it, NaN and infinities included): keys in the same order, compact separators, NaN
  and infinities as ``null``;
- ``orjson`` when it is installed (``fast``): the record's dict, in the same key order, through
  ``orjson.dumps`` (UTF-8 bytes). Its float formatting (Ryu, shortest round-trip text) is
  several times faster than ``float.__repr__``, which dominates these records, and it writes
  NaN and infinities as ``null`` itself. Each number reads back as the same float; only the
  spelling can differ (``1e-7`` or ``0.00001`` for ``1e-07`` and ``1e-05``, ``1e16`` for ``1e+16``).

Every formatter takes plain Python values (``ndarray.tolist()``), never numpy scalars:
``repr(np.float64(x))`` is ``np.float64(x)`` in numpy 2, not a JSON number.
"""

from __future__ import annotations

import math
import json
from typing import Iterable, Sequence

from gateway.recording.writer import dumps

try:  # optional accelerator: every float as the shortest text that reads back as the same float
    import orjson as _orjson
except ImportError:  # pragma: no cover - depends on the environment
    _orjson = None

HAVE_ORJSON = _orjson is not None


class _Null:
    """Formats as ``null`` under ``%r``: stands in for None, NaN and infinities in a value tuple."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "null"


NULL = _Null()


def _key(name: str) -> str:
    return json.dumps(name).replace("%", "%%")


def _object(names: Iterable[str], ph: str) -> str:
    """Template of a flat object of numbers: {"a":<ph>,"b":<ph>}."""
    return "{" + ",".join(_key(n) + ":" + ph for n in names) + "}"


def finite_or_null(values: Sequence[float]) -> list:
    """`values` with every non-finite float (and None) replaced by NULL."""
    return [v if v is not None and math.isfinite(v) else NULL for v in values]


def _all_finite(values: Sequence[float]) -> bool:
    """True when every value is a finite float (one sum: NaN or an infinity makes it non-finite;
    an overflow to infinity only sends a finite list down the slower, equally correct path)."""
    s = sum(values)
    return math.isfinite(s)


def _dumps_fast(obj: dict) -> bytes:
    """orjson's compact JSON (NaN and infinities -> null; numpy scalars as floats)."""
    return _orjson.dumps(obj, default=float)


class RecordText:
    """Formatters of the per-step records, for fixed name lists (state, measured, inputs, hypotheses).

    `fast`: orjson (default: when it is installed), each record as UTF-8 bytes; False: the
    standard library only, each record as str, character for character the dict path's text.
    """

    def __init__(self, state_names: Sequence[str], measured_names: Sequence[str], input_names: Sequence[str],
                 hypotheses: Sequence[str], aux_names: Sequence[str], modes: Sequence[str],
                 fast: bool | None = None):
        self.fast = HAVE_ORJSON if fast is None else bool(fast and HAVE_ORJSON)
        self.state_names = tuple(state_names)
        self.measured_names = tuple(measured_names)
        self.input_names = tuple(input_names)
        self.hypotheses = tuple(hypotheses)
        self.aux_names = tuple(aux_names)
        fixed = ("t",) + self.measured_names + self.input_names + ("mode_name",)
        if set(self.aux_names) & set(fixed):
            raise ValueError("auxiliary names must not repeat the measurement record's other keys")
        # numbers go in as %r (stdlib: the values themselves) or %s (orjson: their text)
        ph = "%s" if self.fast else "%r"
        # /apu/measurement: t, y by name, u by name, mode_name, aux by name
        self._meas = ('{"t":' + ph + "," + _object(self.measured_names + self.input_names, ph)[1:-1]
                      + ',"mode_name":%s' + "".join("," + _key(n) + ":" + ph for n in self.aux_names) + "}")
        self._modes = [json.dumps(m) for m in modes]
        self._mode_names = tuple(modes)
        # /apu/estimate
        self._est = ('{"t":' + ph + ',"state":' + _object(self.state_names, ph) + ',"std":'
                     + _object(self.state_names, ph) + "}")
        # /apu/innovation (gated: the list of names, cached per mask)
        self._innov = ('{"t":' + ph + ',"innovation":' + _object(self.measured_names, ph) + ',"normalized":'
                       + _object(self.measured_names, ph) + ',"nis":' + ph + ',"dof":%d,"gated":%s}')
        self._gated: dict[tuple, tuple[list, str]] = {}
        # /apu/posterior
        self._post = ('{"t":' + ph + ',"posterior":' + _object(self.hypotheses, ph) + ',"map":%s,"map_probability":'
                      + ph + "}")
        self._hyp = {h: json.dumps(h) for h in self.hypotheses}
        self._meas_keys = ("t",) + self.measured_names + self.input_names

    # ------------------------------------------------------------------ records
    def measurement(self, t: float, y: list, valid: list, u: list, u_valid: list, mode_ok: bool,
                    aux: dict) -> str | bytes:
        """{"t", <measured>: y or null, <inputs>: u or null, "mode_name", <aux>} (gateway.pipeline's record).

        `y`, `u` are lists of floats, `valid`, `u_valid` lists of bools; mode_name is
        MODES[int(u[0])] when `mode_ok` (u[0] valid) and in range, else null. `aux` must hold
        exactly the aux names, in order (the assembler's), with floats or None.
        """
        mode = "null"
        if mode_ok:
            k = int(u[0])
            if 0 <= k < len(self._modes):
                mode = self._modes[k]
        if self.fast:
            if all(valid) and all(u_valid):  # the common case: every channel fresh and valid
                d = dict(zip(self._meas_keys, [t, *y, *u]))
            else:
                vals = [t]
                vals += [v if ok else None for v, ok in zip(y, valid)]
                vals += [v if ok else None for v, ok in zip(u, u_valid)]
                d = dict(zip(self._meas_keys, vals))
            d["mode_name"] = self._mode_names[k] if mode != "null" else None
            d.update(aux)
            return _dumps_fast(d)
        vals = [t if math.isfinite(t) else NULL]
        for v, ok in zip(y, valid):
            vals.append(v if ok and math.isfinite(v) else NULL)
        for v, ok in zip(u, u_valid):
            vals.append(v if ok and math.isfinite(v) else NULL)
        vals.append(mode)
        for v in aux.values():
            vals.append(NULL if v is None or not math.isfinite(v) else v)
        return self._meas % tuple(vals)

    def estimate(self, t: float, state: list, std: list) -> str | bytes:
        """{"t", "state": {name: x_i}, "std": {name: sqrt(P_ii)}}."""
        if self.fast:
            names = self.state_names
            return _dumps_fast({"t": t, "state": dict(zip(names, state)), "std": dict(zip(names, std))})
        vals = [t, *state, *std]
        if not _all_finite(vals):
            vals = finite_or_null(vals)
        return self._est % tuple(vals)

    def innovation(self, t: float, innovation: list, normalized: list, nis: float | None, dof: int,
                   gated: list) -> str | bytes:
        """{"t", "innovation": {name: r_i}, "normalized": {name: r_i / sqrt(S_ii)}, "nis", "dof", "gated": [names]}."""
        key = tuple(gated)
        g = self._gated.get(key)
        if g is None:
            names = [n for n, on in zip(self.measured_names, key) if on]
            g = self._gated[key] = (names, dumps(names).decode())  # the names (never changed) and their text
        if self.fast:
            names = self.measured_names
            return _dumps_fast({"t": t, "innovation": dict(zip(names, innovation)),
                                "normalized": dict(zip(names, normalized)), "nis": nis, "dof": dof,
                                "gated": g[0]})
        vals = [t, *innovation, *normalized, nis]
        if not _all_finite(vals[:-1]):
            vals = finite_or_null(vals[:-1]) + [nis]
        if nis is None or not math.isfinite(nis):
            vals[-1] = NULL
        vals.append(dof)
        vals.append(g[1])
        return self._innov % tuple(vals)

    def posterior(self, t: float, posterior: list, map_hypothesis: str, map_probability: float) -> str | bytes:
        """{"t", "posterior": {hypothesis: P}, "map", "map_probability"}."""
        h = self._hyp.get(map_hypothesis)
        if h is None:
            h = json.dumps(map_hypothesis)
        if self.fast:
            return _dumps_fast({"t": t, "posterior": dict(zip(self.hypotheses, posterior)), "map": map_hypothesis,
                                "map_probability": map_probability})
        vals = [t, *posterior, map_probability]
        if not _all_finite(vals):
            vals = finite_or_null(vals)
        vals.insert(len(vals) - 1, h)
        return self._post % tuple(vals)
