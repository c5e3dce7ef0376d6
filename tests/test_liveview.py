"""The Foxglove live view: a real WebSocket client against `apugw replay --foxglove` and the server.

The client speaks Foxglove's WebSocket protocol itself (websockets, no Foxglove library on the
client side): the subprotocol, serverInfo, advertise, subscribe, binary message data
(opcode 1, u32 subscription id, u64 log time ns, payload), and what the server answers to a
client that tries to publish, call a service or set parameters. Ports are ephemeral (port 0).
"""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk (the test extra installs it)")
ws_client = pytest.importorskip("websockets.sync.client")
jsonschema = pytest.importorskip("jsonschema")

from gateway.recording.reader import iter_json  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
PY = [sys.executable, "-m", "gateway"]
URL = re.compile(r"Foxglove live view: (wss?://\S+)")


@pytest.fixture(scope="module")
def faulty_cycle(tmp_path_factory) -> Path:
    """A cycle with a large EGT fault injected (which faults the diagnosis raises is read from the log)."""
    path = tmp_path_factory.mktemp("liveview") / "egt.mcap"
    subprocess.run(PY + ["sim", "--fault", "egt_overtemp", "--magnitude", "120", "--onset", "50",
                         "--duration", "100", "--seed", "1", "-o", str(path)],
                   check=True, capture_output=True, timeout=300)
    return path


@pytest.fixture(scope="module")
def plain_replay(faulty_cycle, tmp_path_factory) -> Path:
    """The same cycle replayed without --foxglove: what serving must not change."""
    out = tmp_path_factory.mktemp("plain") / "plain.mcap"
    subprocess.run(PY + ["replay", str(faulty_cycle), "--log", str(out)], check=True, capture_output=True,
                   timeout=300)
    return out


def _start_served_replay(src: Path, out: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    """`apugw replay --foxglove 127.0.0.1:0 --foxglove-wait 120` in the background; (process, ws url)."""
    proc = subprocess.Popen(PY + ["replay", str(src), "--log", str(out), "--foxglove", "127.0.0.1:0",
                                  "--foxglove-wait", "120", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        m = URL.search(line)
        if m:
            return proc, m.group(1)
    proc.wait(30)
    raise AssertionError(f"no live-view address printed: {''.join(lines)}")


def _handshake(conn) -> tuple[dict, dict[str, dict]]:
    """serverInfo, then the advertised channels by topic (advertise may come in several messages)."""
    info = json.loads(conn.recv(timeout=30))
    assert info["op"] == "serverInfo"
    channels: dict[str, dict] = {}
    while True:
        try:
            msg = conn.recv(timeout=2)
        except TimeoutError:
            break
        op = json.loads(msg)
        assert op["op"] == "advertise", op
        channels.update({c["topic"]: c for c in op["channels"]})
        if "/apu/health" in channels and "/can/frames" in channels and "/apu/posterior" in channels:
            break
    return info, channels


def _message_data(frame: bytes) -> tuple[int, int, bytes]:
    """(subscription id, log time ns, payload) of a server messageData frame."""
    op, sub, log_time = struct.unpack_from("<BIQ", frame)
    assert op == 1, f"binary opcode {op}, expected 1 (messageData)"
    return sub, log_time, frame[13:]


def _health_events(records) -> list[tuple]:
    return [(round(h["t"], 6), h["event"]["kind"], h["event"]["fault"]) for h in records if h.get("event")]


def test_client_receives_health_and_posterior_as_in_the_mcap(faulty_cycle, tmp_path):
    out = tmp_path / "served.mcap"
    proc, url = _start_served_replay(faulty_cycle, out, "--speed", "20")
    got: dict[int, list] = {}
    try:
        with ws_client.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=30) as conn:
            assert conn.subprotocol in SUBPROTOCOLS
            info, channels = _handshake(conn)
            # read-only by construction: nothing a client could publish, call or set
            assert not set(info["capabilities"]) & {"clientPublish", "parameters", "parametersSubscribe",
                                                    "services", "connectionGraph", "playbackControl"}
            wanted = {1: channels["/apu/health"], 2: channels["/apu/posterior"]}
            conn.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sub, "channelId": ch["id"]} for sub, ch in wanted.items()]}))
            for frame in conn:                 # until the replay ends and the server closes
                if isinstance(frame, bytes):
                    sub, log_time, payload = _message_data(frame)
                    got.setdefault(sub, []).append((log_time, payload))
    finally:
        rc = proc.wait(300)
    assert rc == 0
    assert set(got) <= set(wanted), "data arrived for a subscription the client did not make"
    validators = {}
    for sub, ch in wanted.items():
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        validators[sub] = jsonschema.Draft202012Validator(json.loads(ch["schema"]))
    decoded: dict[int, list[dict]] = {}
    for sub, items in got.items():
        for log_time, payload in items:
            obj = json.loads(payload)
            validators[sub].validate(obj)
            assert log_time == int(obj["t"] * 1e9), "message time is not the record's frame time"
            decoded.setdefault(sub, []).append(obj)
    assert decoded.get(2), "no /apu/posterior message arrived"
    # the served schemas are the file's: the same JSON Schema text for the same topic
    assert json.loads(wanted[1]["schema"]) == _mcap_schema(out, "/apu/health")
    assert json.loads(wanted[2]["schema"]) == _mcap_schema(out, "/apu/posterior")
    socket_health = decoded.get(1, [])
    file_health = list(iter_json(out, "/apu/health"))
    raised_file = {f for _t, kind, f in _health_events(file_health) if kind == "raised"}
    raised_socket = {f for _t, kind, f in _health_events(socket_health) if kind == "raised"}
    assert raised_file, "the diagnosis raised nothing on this cycle: the test needs a larger fault"
    assert raised_socket == raised_file
    # what came over the socket is the file's /apu/health, record for record (the server may close
    # before the very last ones are sent, so a prefix)
    assert socket_health == file_health[:len(socket_health)]


def _mcap_schema(path: Path, topic: str) -> dict:
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    ch = next(c for c in summary.channels.values() if c.topic == topic)
    return json.loads(summary.schemas[ch.schema_id].data)


def test_a_client_that_never_reads_changes_nothing_in_the_log(faulty_cycle, plain_replay, tmp_path):
    out = tmp_path / "stuck.mcap"
    proc, url = _start_served_replay(faulty_cycle, out, "--speed", "0")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # a small window: the server's writes stall
    host, port = url.rsplit("/", 1)[-1].rsplit(":", 1)
    sock.connect((host, int(port)))
    try:
        with ws_client.connect(url, sock=sock, subprotocols=SUBPROTOCOLS, open_timeout=30, max_queue=1) as conn:
            _info, channels = _handshake(conn)
            conn.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": ch["id"]} for i, ch in enumerate(channels.values())]}))
            rc = proc.wait(300)               # never reads again while the whole cycle is served
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, proc.stderr.read()
    served = [m for m, _d in _frames(out)]
    plain = [m for m, _d in _frames(plain_replay)]
    assert len(served) == len(plain) > 0
    assert list(iter_json(out, "/apu/health")) == list(iter_json(plain_replay, "/apu/health"))
    assert list(iter_json(out, "/gateway/events")) == list(iter_json(plain_replay, "/gateway/events"))
    stats = list(iter_json(out, "/gateway/stats"))
    assert stats[-1]["frames_rx"] == list(iter_json(plain_replay, "/gateway/stats"))[-1]["frames_rx"]
    fox = stats[-1]["foxglove"]
    assert fox["subscriptions"] == len(channels) and fox["clients"] == 1
    assert fox["served"] > 0 and fox["serve_errors"] == 0
    assert "foxglove" not in list(iter_json(plain_replay, "/gateway/stats"))[-1]
    # the client lost messages on its own socket, and the SDK said so (it does not say how many)
    assert fox["outbox_full_notices"] >= 1
    stats_schema = jsonschema.Draft202012Validator(_mcap_schema(out, "/gateway/stats"))
    for rec in stats:
        stats_schema.validate(rec)


def _frames(path: Path):
    from gateway.recording.reader import iter_frames
    return list(iter_frames(path))


# ----------------------------------------------------------------------------- in-process server

@pytest.fixture()
def live_pipeline():
    """A pipeline whose records go to a CollectingSink (the log's stand-in) and to the live view."""
    from gateway.config import load_config
    from gateway.contract import load_database
    from gateway.liveview.server import LiveViewServer
    from gateway.liveview.sink import FoxgloveSink
    from gateway.pipeline import CollectingSink, Pipeline
    from gateway.runtime.sinks import TeeSink
    db = load_database()
    server = LiveViewServer("127.0.0.1", 0)
    log = CollectingSink()
    pipeline = Pipeline(db, load_config(), TeeSink(log, FoxgloveSink(server, db)), ts_source="recorded")
    yield server, pipeline, log
    server.stop()


def _frames_of_cycle(seconds: float):
    from sim.scenario import Scenario, run_scenario
    return run_scenario(Scenario(duration_s=seconds, seed=2)).frames


def test_publish_service_and_parameter_requests_are_refused(live_pipeline):
    server, pipeline, log = live_pipeline
    frames = _frames_of_cycle(10.0)
    with ws_client.connect(f"ws://127.0.0.1:{server.port}", subprotocols=SUBPROTOCOLS, open_timeout=30) as conn:
        info, channels = _handshake(conn)
        assert info["capabilities"] == []
        for m in frames[:500]:
            pipeline.on_frame(m)
        before = (len(log.frames), {k: len(v) for k, v in log.records.items()}, pipeline.stats.frames_rx)
        conn.send(json.dumps({"op": "advertise", "channels": [
            {"id": 7, "topic": "/can/frames", "encoding": "json", "schemaName": "apugw.CanFrame"}]}))
        refused = json.loads(conn.recv(timeout=10))
        assert refused["op"] == "status" and refused["level"] == 2 and "clientPublish" in refused["message"]
        # a frame published on the channel it tried to advertise: the server knows no such channel
        frame = {"t": 1.0, "id": 0x100, "ext": False, "data": "00"}
        conn.send(struct.pack("<BI", 1, 7) + json.dumps(frame).encode())
        refused = json.loads(conn.recv(timeout=10))
        assert refused["op"] == "status" and refused["level"] == 2 and "7" in refused["message"]
        conn.send(struct.pack("<BIII", 2, 1, 42, 4) + b"json" + b"{}")   # serviceCallRequest
        failure = json.loads(conn.recv(timeout=10))
        assert failure == {"op": "serviceCallFailure", "serviceId": 1, "callId": 42,
                           "message": failure["message"]} and "services" in failure["message"]
        conn.send(json.dumps({"op": "setParameters", "parameters": [{"name": "x", "value": 1}], "id": "p"}))
        refused = json.loads(conn.recv(timeout=10))
        assert refused["op"] == "status" and refused["level"] == 2 and "parameters" in refused["message"]
        after = (len(log.frames), {k: len(v) for k, v in log.records.items()}, pipeline.stats.frames_rx)
    assert after == before, "something a client sent reached the pipeline or the log"


def test_decoded_ecu_signals_and_events_are_served(live_pipeline):
    server, pipeline, log = live_pipeline
    frames = _frames_of_cycle(5.0)
    with ws_client.connect(f"ws://127.0.0.1:{server.port}", subprotocols=SUBPROTOCOLS, open_timeout=30) as conn:
        _info, channels = _handshake(conn)
        ecu = channels["/ecu/APU_EngineData1"]
        events = channels["/gateway/events"]
        assert events["schemaName"] == "foxglove.Log"
        conn.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ecu["id"]},
                                                                    {"id": 2, "channelId": events["id"]}]}))
        while server.counts.subscriptions < 2:     # the server tells its listener
            time.sleep(0.01)
        for m in frames:
            pipeline.on_frame(m)
        pipeline.finish()
        validator = jsonschema.Draft202012Validator(json.loads(ecu["schema"]))
        sent = [m for m in frames if m.arbitration_id == pipeline.db.get_message_by_name("APU_EngineData1").frame_id]
        ecu_msgs, n_events = [], 0
        while len(ecu_msgs) < len(sent) or n_events < 1:
            sub, log_time, payload = _message_data(conn.recv(timeout=10))
            if sub == 1:
                obj = json.loads(payload)
                validator.validate(obj)
                ecu_msgs.append((log_time, obj))
            else:
                n_events += 1
    decoded = pipeline.db.decode_message("APU_EngineData1", sent[-1].data, decode_choices=False)
    assert ecu_msgs[-1][0] == int(sent[-1].timestamp * 1e9)
    assert ecu_msgs[-1][1]["EGT"] == pytest.approx(decoded["EGT"])
    assert ecu_msgs[-1][1]["RotorSpeed"] == pytest.approx(decoded["RotorSpeed"])
    assert n_events >= 1 and log.records["/gateway/events"]


def test_missing_sdk_is_a_usage_error_naming_the_extra(faulty_cycle):
    code = ("import sys; sys.modules['foxglove'] = None\n"   # as if foxglove-sdk were not installed
            "from gateway.cli import main\n"
            f"sys.exit(main(['replay', {str(faulty_cycle)!r}, '--foxglove', '0']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "apu-gateway[foxglove]" in r.stderr


@pytest.mark.parametrize("text, expected", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                            ("[::1]:0", ("::1", 0)), ("localhost:8765", ("localhost", 8765))])
def test_address_parsing(text, expected):
    from gateway.liveview.options import parse_address
    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["", "host:", "99999", "a:b", "1.2.3.4:-1"])
def test_bad_address_is_a_usage_error(text):
    from gateway.errors import UsageError
    from gateway.liveview.options import parse_address
    with pytest.raises(UsageError, match="--foxglove"):
        parse_address(text)


def test_bad_address_exits_2_before_anything_is_written(faulty_cycle, tmp_path):
    out = tmp_path / "never.mcap"
    r = subprocess.run(PY + ["replay", str(faulty_cycle), "--log", str(out), "--foxglove", "host:"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--foxglove 'host:'" in r.stderr
    assert not out.exists()


def _served(cmd: list[str], topics: tuple[str, ...]) -> tuple[dict[str, dict], dict[str, list[tuple[int, dict]]], int]:
    """Run `cmd` (prints the live-view address), subscribe to `topics`, read until the server closes:
    (advertised channels by topic, topic -> [(log time ns, record)], exit code)."""
    proc = subprocess.Popen(PY + cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = None
    for line in proc.stderr:
        m = URL.search(line)
        if m:
            url = m.group(1)
            break
    assert url, proc.wait(60)
    got: dict[str, list] = {t: [] for t in topics}
    try:
        with ws_client.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=30) as conn:
            _info, channels = _handshake(conn)
            conn.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(topics)]}))
            for frame in conn:
                if isinstance(frame, bytes):
                    sub, log_time, payload = _message_data(frame)
                    got[topics[sub]].append((log_time, json.loads(payload)))
    finally:
        rc = proc.wait(300)
    for t in topics:
        validator = jsonschema.Draft202012Validator(json.loads(channels[t]["schema"]))
        for log_time, obj in got[t]:
            validator.validate(obj)
            assert log_time == int(obj["t"] * 1e9)
    return channels, got, rc


def test_sim_on_a_bus_serves_its_frames_decoded_and_its_truth(virtual_channel):
    _channels, got, rc = _served(["sim", "-i", "virtual", "-c", virtual_channel, "--duration", "6",
                                  "--foxglove", "127.0.0.1:0"], ("/ecu/APU_EngineData1", "/sim/truth"))
    assert rc == 0
    assert got["/ecu/APU_EngineData1"] and got["/sim/truth"]
    # the decoded EGT follows the plant's true EGT (sensor noise and lag, one frame period apart)
    truth = got["/sim/truth"]
    for _ns, rec in got["/ecu/APU_EngineData1"][-20:]:
        near = min(truth, key=lambda x: abs(x[1]["t"] - rec["t"]))[1]
        assert abs(near["t"] - rec["t"]) < 0.1
        assert rec["EGT"] == pytest.approx(near["egt"], rel=0.15)


def test_demo_serves_truth_beside_the_estimate(tmp_path):
    out = tmp_path / "demo.mcap"
    _channels, got, rc = _served(["demo", "--duration", "20", "--speed", "0", "-q", "--log", str(out),
                                  "--foxglove", "127.0.0.1:0", "--foxglove-wait", "120"],
                                 ("/sim/truth", "/apu/estimate"))
    assert rc == 0
    assert got["/sim/truth"] and got["/apu/estimate"]
    file_estimates = list(iter_json(out, "/apu/estimate"))
    assert [r for _ns, r in got["/apu/estimate"]] == file_estimates[:len(got["/apu/estimate"])]


def test_run_serves_its_stats_with_the_serving_counts(virtual_channel):
    _channels, got, rc = _served(["run", "-i", "virtual", "-c", virtual_channel, "--duration", "4", "--no-log",
                                  "-q", "--foxglove", "127.0.0.1:0"], ("/gateway/stats",))
    assert rc == 0
    stats = [rec for _ns, rec in got["/gateway/stats"]]
    assert stats, "no /gateway/stats over the socket"
    assert stats[-1]["foxglove"]["subscriptions"] == 1 and stats[-1]["foxglove"]["clients"] == 1


@pytest.fixture(scope="module")
def tls_pair(tmp_path_factory) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and its PKCS#8 key, made with openssl."""
    import shutil
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("tls")
    cert, key = d / "cert.pem", d / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True, timeout=60)
    return cert, key


def test_tls_serves_wss_only(faulty_cycle, tls_pair, tmp_path):
    import ssl
    cert, key = tls_pair
    proc, url = _start_served_replay(faulty_cycle, tmp_path / "tls.mcap", "--speed", "0",
                                     "--foxglove-tls", str(cert), str(key))
    try:
        assert url.startswith("wss://")
        plain = url.replace("wss://", "ws://")
        with pytest.raises(Exception):   # the server speaks TLS only: a plain handshake fails
            ws_client.connect(plain, subprotocols=SUBPROTOCOLS, open_timeout=10).close()
        ctx = ssl.create_default_context(cafile=str(cert))
        with ws_client.connect(url, ssl=ctx, subprotocols=SUBPROTOCOLS, open_timeout=30) as conn:
            info, channels = _handshake(conn)
            assert info["op"] == "serverInfo" and "/apu/health" in channels
            conn.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": channels["/apu/posterior"]["id"]}]}))
            sub, _t, payload = _message_data(next(f for f in conn if isinstance(f, bytes)))
            assert sub == 1 and "map" in json.loads(payload)
    finally:
        rc = proc.wait(300)
    assert rc == 0


def test_tls_needs_pem_files(faulty_cycle, tmp_path):
    bad = tmp_path / "not.pem"
    bad.write_text("hello")
    r = subprocess.run(PY + ["replay", str(faulty_cycle), "--foxglove", "0", "--foxglove-tls", str(bad), str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not PEM" in r.stderr
    r = subprocess.run(PY + ["replay", str(faulty_cycle), "--foxglove-tls", str(bad), str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "only with --foxglove" in r.stderr


@pytest.mark.parametrize("cmd, options", [("run", ["--foxglove", "--foxglove-tls"]),
                                          ("replay", ["--foxglove", "--foxglove-tls", "--speed", "--foxglove-wait"]),
                                          ("demo", ["--foxglove", "--foxglove-tls", "--speed", "--foxglove-wait"]),
                                          ("sim", ["--foxglove", "--foxglove-tls"])])
def test_help_documents_the_live_view_options(cmd, options):
    r = subprocess.run(PY + [cmd, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    words = set(r.stdout.replace(",", " ").replace("[", " ").replace("]", " ").split())
    assert not [o for o in options if o not in words]
    assert "apu-gateway[foxglove]" in r.stdout
