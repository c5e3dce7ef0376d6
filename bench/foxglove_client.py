"""A live view with one real client, for the benchmarks (bench_pipeline's foxglove_* figures).

    with served(db) as view: ...      # view.sink: a FoxgloveSink whose server has one client

The client is another process (as Foxglove is): it connects with the Foxglove subprotocol,
subscribes to every advertised channel and reads until the server closes; `view.received` is
how many messages it got. Run as a script, it is that client: python bench/foxglove_client.py URL
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from dataclasses import dataclass


@dataclass
class ServedView:
    sink: object
    server: object
    received: int | None = None


@contextlib.contextmanager
def served(db, subscribe_timeout_s: float = 60.0):
    from gateway.liveview.server import LiveViewServer
    from gateway.liveview.sink import FoxgloveSink
    server = LiveViewServer("127.0.0.1", 0)
    view = ServedView(FoxgloveSink(server, db), server)
    client = subprocess.Popen([sys.executable, __file__, server.url], stdout=subprocess.PIPE, text=True)
    try:
        if not server.wait_for_subscriber(subscribe_timeout_s):
            raise RuntimeError("the benchmark's Foxglove client did not subscribe")
        n = len(view.sink._channels) + 1          # every JSON channel and the foxglove.Log one
        deadline = time.monotonic() + subscribe_timeout_s
        while server.counts.subscriptions < n and time.monotonic() < deadline:
            time.sleep(0.01)
        yield view
    finally:
        server.stop()
        try:
            out, _ = client.communicate(timeout=30)
            view.received = int(out.split()[-1]) if out.strip() else None
        except (subprocess.TimeoutExpired, ValueError):
            client.kill()


def _client(url: str) -> int:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    n = 0
    with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], max_size=None) as conn:
        channels = []
        try:
            for msg in conn:
                if isinstance(msg, bytes):
                    n += 1
                    continue
                op = json.loads(msg)
                if op.get("op") == "advertise":
                    new = [c["id"] for c in op["channels"]]
                    conn.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": len(channels) + i, "channelId": cid} for i, cid in enumerate(new)]}))
                    channels += new
        except ConnectionClosed:
            pass
    return n


if __name__ == "__main__":
    print(_client(sys.argv[1]), flush=True)
