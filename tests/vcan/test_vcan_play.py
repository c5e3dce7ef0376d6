"""`apugw play` on a real SocketCAN vcan0, checked with can-utils and cantools' own CLI.

A recorded scenario is played onto vcan0 while `candump -L vcan0` records it; decoding
that candump log with `cantools decode dbc/apu.dbc` (the CLI, candump text on stdin)
must give the signal values of the recorded file, frame for frame.
Runs where vcan0 exists, or through ../shared/vcan/vcan-uml.sh (slow imports: keep it short).
"""

from __future__ import annotations

import re
import sys

import pytest

from gateway.cli import main
from gateway.contract import load_database
from test_player_helpers import recorded_scenario, write_recording

pytestmark = pytest.mark.vcan

_DECODED = re.compile(r"^\((?P<t>[\d.]+)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]+)#(?P<data>[0-9A-Fa-f]*).*?::\s*"
                      r"(?P<msg>\w+)\((?P<sigs>.*)\)\s*$")


def _signals(text: str) -> dict[str, float]:
    out = {}
    for part in text.split(","):
        name, value = part.split(":", 1)
        out[name.strip()] = float(value.strip().split()[0])
    return out


def test_play_onto_vcan0_decodes_to_the_recorded_values(tmp_dir, dbc_path, vcan_channel, can_utils, capsys):
    frames = recorded_scenario(0.6, dbc_path=dbc_path)   # ~100 frames, 0.6 s at 1x
    rec = write_recording(tmp_dir / "scenario.blf", frames)
    dump = can_utils.candump(vcan_channel, tmp_dir / "candump.log")
    rc = main(["play", str(rec), "-i", "socketcan", "-c", vcan_channel])
    out = capsys.readouterr().out
    lines = dump.stop()
    assert rc == 0, out
    assert f"played {len(frames)} of {len(frames)} frames" in out
    assert len(lines) == len(frames), f"candump saw {len(lines)} of {len(frames)} frames"

    decoded = can_utils.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                             "--no-decode-choices", str(dbc_path)],
                            input="\n".join(lines) + "\n", timeout=120).stdout.splitlines()
    db = load_database(dbc_path)
    assert len(decoded) == len(frames)
    for line, original in zip(decoded, frames):
        m = _DECODED.match(line)
        assert m, f"cantools decode gave {line!r}"
        assert m["ch"] == vcan_channel
        assert int(m["id"], 16) == original.arbitration_id
        assert bytes.fromhex(m["data"]) == bytes(original.data)
        want = db.decode_message(original.arbitration_id, original.data, decode_choices=False)
        assert m["msg"] == db.get_message_by_frame_id(original.arbitration_id).name
        assert _signals(m["sigs"]) == pytest.approx({k: float(v) for k, v in want.items()}, rel=1e-6)
