"""The README's two-terminal live-view workflow on a real SocketCAN vcan0.

`apugw run -i socketcan -c vcan0 --foxglove` and `apugw sim -i socketcan -c vcan0` as two
processes; a real WebSocket client subscribed to the decoded ECU signals and /apu/health gets
what the gateway logged, at the frames' times.
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys

import pytest

pytestmark = pytest.mark.vcan

pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk (the test extra installs it)")
ws_client = pytest.importorskip("websockets.sync.client")

PY = [sys.executable, "-m", "gateway"]
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def test_two_terminal_bench_workflow_serves_what_the_gateway_logs(tmp_dir, vcan_channel):
    from gateway.recording.reader import iter_frames, iter_json
    log = tmp_dir / "run.mcap"
    gw = subprocess.Popen(PY + ["run", "-i", "socketcan", "-c", vcan_channel, "--duration", "40", "-q",
                                "--log", str(log), "--foxglove", "127.0.0.1:0"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = None
    for line in gw.stderr:
        m = re.search(r"Foxglove live view: (ws://\S+)", line)
        if m:
            url = m.group(1)
            break
    assert url, gw.wait(60)
    topics = ("/ecu/APU_EngineData1", "/apu/health")
    got: dict[str, list] = {t: [] for t in topics}
    with ws_client.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=60) as conn:
        json.loads(conn.recv(timeout=60))                       # serverInfo
        channels = {}
        while not all(t in channels for t in topics):
            channels.update({c["topic"]: c for c in json.loads(conn.recv(timeout=60))["channels"]})
        conn.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(topics)]}))
        sim = subprocess.Popen(PY + ["sim", "-i", "socketcan", "-c", vcan_channel, "--duration", "25",
                                     "--seed", "5"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for frame in conn:                                       # until the gateway stops
            if isinstance(frame, bytes):
                _op, sub, log_time = struct.unpack_from("<BIQ", frame)
                got[topics[sub]].append((log_time, json.loads(frame[13:])))
    assert sim.wait(120) == 0, sim.stderr.read()
    assert gw.wait(120) == 0
    from gateway.contract import load_database
    engine_id = load_database().get_message_by_name("APU_EngineData1").frame_id
    logged = [m for m, d in iter_frames(log) if d == "rx" and m.arbitration_id == engine_id]
    served = got["/ecu/APU_EngineData1"]
    assert served and len(served) <= len(logged)
    stamps = {int(m.timestamp * 1e9) for m in logged}
    assert all(ns in stamps for ns, _rec in served), "a served ECU record at a time no logged frame has"
    file_health = list(iter_json(log, "/apu/health"))
    socket_health = [rec for _ns, rec in got["/apu/health"]]
    assert socket_health and socket_health == file_health[:len(socket_health)]
