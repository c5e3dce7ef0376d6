"""JSON text of the pipeline's per-step records, from templates prepared once per topic.

Four records are logged at every estimator step (/apu/measurement, /apu/estimate,
/apu/innovation, /apu/posterior). Building a dict for each and handing it to
``json.dumps`` costs more than the values' float formatting itself, so the text is
made here directly: the keys, braces and commas of a record are fixed, only the
numbers change, so each record is one ``%`` format of a template with its values.

The text is exactly what :func:`gateway.recording.writer.dumps` gives for the dict the
pipeline would otherwise build (tests check it, NaN and infinities included): keys in
the same order, compact separators, floats as ``float.__repr__`` (the shortest text
that reads back as the same float, which is what ``json`` writes), NaN and infinities
as ``null``.

Every formatter takes plain Python values (``ndarray.tolist()``), never numpy scalars:
``repr(np.float64(x))`` is ``np.float64(x)`` in numpy 2, not a JSON number.
"""

from __future__ import annotations

import json
from typing import Iterable, Sequence

from gateway.recording.writer import dumps


class _Null:
    """Formats as ``null`` under ``%r``: stands in for None, NaN and infinities in a value tuple."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "null"


NULL = _Null()


def _key(name: str) -> str:
    return json.dumps(name)


def _object(names: Iterable[str]) -> str:
    """Template of a flat object of numbers: {"a":%r,"b":%r}."""
    return "{" + ",".join(_key(n).replace("%", "%%") + ":%r" for n in names) + "}"


def finite_or_null(values: Sequence[float]) -> list:
    """`values` with every non-finite float (and None) replaced by NULL."""
    return [v if v is not None and v - v == 0.0 else NULL for v in values]


def _all_finite(values: Sequence[float]) -> bool:
    """True when every value is a finite float (one sum: NaN or an infinity makes it non-finite;
    an overflow to infinity only sends a finite list down the slower, equally correct path)."""
    s = sum(values)
    return s - s == 0.0


class RecordText:
    """Formatters of the per-step records, for fixed name lists (state, measured, inputs, hypotheses)."""

    def __init__(self, state_names: Sequence[str], measured_names: Sequence[str], input_names: Sequence[str],
                 hypotheses: Sequence[str], aux_names: Sequence[str], modes: Sequence[str]):
        self.state_names = tuple(state_names)
        self.measured_names = tuple(measured_names)
        self.input_names = tuple(input_names)
        self.hypotheses = tuple(hypotheses)
        self.aux_names = tuple(aux_names)
        self._n_state = len(self.state_names)
        self._n_meas = len(self.measured_names)
        fixed = ("t",) + self.measured_names + self.input_names + ("mode_name",)
        if set(self.aux_names) & set(fixed):
            raise ValueError("auxiliary names must not repeat the measurement record's other keys")
        # /apu/measurement: t, y by name, u by name, mode_name, aux by name
        self._meas = ('{"t":%r,' + _object(self.measured_names + self.input_names)[1:-1]
                      + ',"mode_name":%s' + "".join("," + _key(n).replace("%", "%%") + ":%r" for n in self.aux_names) + "}")
        self._modes = [_key(m) for m in modes]
        # /apu/estimate
        self._est = '{"t":%r,"state":' + _object(self.state_names) + ',"std":' + _object(self.state_names) + "}"
        # /apu/innovation (gated: the list of names, cached per mask)
        self._innov = ('{"t":%r,"innovation":' + _object(self.measured_names) + ',"normalized":'
                       + _object(self.measured_names) + ',"nis":%r,"dof":%d,"gated":%s}')
        self._gated: dict[tuple, str] = {}
        # /apu/posterior
        self._post = '{"t":%r,"posterior":' + _object(self.hypotheses) + ',"map":%s,"map_probability":%r}'
        self._hyp = {h: _key(h) for h in self.hypotheses}

    # ------------------------------------------------------------------ records
    def measurement(self, t: float, y: list, valid: list, u: list, u_valid: list, mode_ok: bool,
                    aux: dict) -> str:
        """{"t", <measured>: y or null, <inputs>: u or null, "mode_name", <aux>} (gateway.pipeline's record).

        `y`, `u` are lists of floats, `valid`, `u_valid` lists of bools; mode_name is
        MODES[int(u[0])] when `mode_ok` (u[0] valid) and in range, else null. `aux` must hold
        exactly the aux names, in order (the assembler's), with floats or None.
        """
        vals = [t if t - t == 0.0 else NULL]
        for v, ok in zip(y, valid):
            vals.append(v if ok and v - v == 0.0 else NULL)
        for v, ok in zip(u, u_valid):
            vals.append(v if ok and v - v == 0.0 else NULL)
        mode = "null"
        if mode_ok:
            k = int(u[0])
            if 0 <= k < len(self._modes):
                mode = self._modes[k]
        vals.append(mode)
        for v in aux.values():
            vals.append(NULL if v is None or v - v != 0.0 else v)
        return self._meas % tuple(vals)

    def estimate(self, t: float, state: list, std: list) -> str:
        """{"t", "state": {name: x_i}, "std": {name: sqrt(P_ii)}}."""
        vals = [t, *state, *std]
        if not _all_finite(vals):
            vals = finite_or_null(vals)
        return self._est % tuple(vals)

    def innovation(self, t: float, innovation: list, normalized: list, nis: float | None, dof: int,
                   gated: list) -> str:
        """{"t", "innovation": {name: r_i}, "normalized": {name: r_i / sqrt(S_ii)}, "nis", "dof", "gated": [names]}."""
        vals = [t, *innovation, *normalized]
        if not _all_finite(vals):
            vals = finite_or_null(vals)
        key = tuple(gated)
        g = self._gated.get(key)
        if g is None:
            g = self._gated[key] = dumps([n for n, on in zip(self.measured_names, key) if on]).decode()
        vals.append(NULL if nis is None or nis - nis != 0.0 else nis)
        vals.append(dof)
        vals.append(g)
        return self._innov % tuple(vals)

    def posterior(self, t: float, posterior: list, map_hypothesis: str, map_probability: float) -> str:
        """{"t", "posterior": {hypothesis: P}, "map", "map_probability"}."""
        vals = [t, *posterior]
        if not _all_finite(vals):
            vals = finite_or_null(vals)
        h = self._hyp.get(map_hypothesis)
        if h is None:
            h = json.dumps(map_hypothesis)
        vals.append(h)
        vals.append(map_probability if map_probability - map_probability == 0.0 else NULL)
        return self._post % tuple(vals)
