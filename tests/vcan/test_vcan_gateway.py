"""The live gateway on a real SocketCAN vcan0 (issue 2): can-utils in, can-utils out.

`cansend` puts APU_EngineData1 frames on vcan0 while `apugw run -i socketcan -c vcan0`
runs; the gateway must log them raw and decode them to the values cantools gives, and
`candump` must see the frames the gateway sends. Short: the UML guest is slow to import.
"""

from __future__ import annotations

import threading
import time

import pytest

from gateway.cli import main
from gateway.codec.e2e import protect
from gateway.contract import e2e_data_id, load_database
from gateway.recording.reader import iter_frames, iter_json

pytestmark = pytest.mark.vcan


def test_gateway_decodes_cansend_frames_and_candump_sees_its_frames(tmp_dir, dbc_path, vcan_channel, can_utils,
                                                                   capsys):
    db = load_database(dbc_path)
    m1 = db.get_message_by_name("APU_EngineData1")
    sent = []
    for k, rpm in enumerate((12000.0, 25000.0, 38000.0, 49000.0, 50500.0)):
        sig = {"CRC": 0, "Counter": k, "RotorSpeed": rpm, "EGT": 600.0 + 10 * k, "FuelFlow": 50.0 + 5 * k}
        sent.append(bytes(protect(bytearray(m1.encode(sig, strict=False)), e2e_data_id(m1), k)))
    dump = can_utils.candump(vcan_channel, tmp_dir / "candump.log")
    before = can_utils.receivers(vcan_channel) or 0
    errors: list[BaseException] = []

    def ecu() -> None:  # waits for the gateway's socket, then plays the ECU with cansend
        try:
            deadline = time.monotonic() + 3   # the gateway runs 6 s: send well within them
            while (can_utils.receivers(vcan_channel) or 0) <= before and time.monotonic() < deadline:
                time.sleep(0.02)  # without /proc/net/can this simply waits the 3 s
            time.sleep(0.2)
            for data in sent:
                can_utils.cansend(vcan_channel, f"{m1.frame_id:03X}#{data.hex().upper()}")
                time.sleep(0.02)
        except BaseException as exc:  # pytest.fail inside a thread: hand it to the test
            errors.append(exc)

    thread = threading.Thread(target=ecu, daemon=True)
    thread.start()
    log = tmp_dir / "run.mcap"
    rc = main(["run", "-i", "socketcan", "-c", vcan_channel, "--duration", "6", "--log", str(log), "-q"])
    thread.join(30)
    lines = dump.stop()
    err = capsys.readouterr().err
    assert not errors, errors
    assert rc == 0, err

    rx = [bytes(m.data) for m, d in iter_frames(log) if d == "rx" and m.arbitration_id == m1.frame_id]
    assert rx == sent                                    # every frame logged raw, in order
    rpm_logged = [r["rotor_speed"] for r in iter_json(log, "/apu/measurement") if r.get("rotor_speed") is not None]
    for data in sent:
        want = db.decode_message(m1.frame_id, data)["RotorSpeed"]
        assert any(abs(v - want) < 1e-6 for v in rpm_logged), (want, rpm_logged[-10:])

    gw_ids = {db.get_message_by_name(n).frame_id for n in ("GW_HealthStatus", "GW_Heartbeat")}
    seen = {int(ln.split()[2].split("#")[0], 16) for ln in lines}
    assert gw_ids & seen, f"candump saw no gateway frame; ids seen: {sorted(hex(i) for i in seen)}"
