"""The Foxglove WebSocket server of the live view (the shell around foxglove-sdk).

foxglove-sdk's server runs on its own threads (Rust, tokio). `Channel.log` hands a message to
each subscribed client's outbox with a non-blocking send; when a client's outbox (the SDK's
`message_backlog_size` messages) is full because the client reads too slowly, the SDK drops that
client's oldest message to make room. So the bus loop never waits on a socket, and a slow client
loses messages on its own connection only.

The SDK does not report how many messages it dropped. What is counted here (`counts()`, into
/gateway/stats) is what can be known: messages handed to the server for a subscribed channel,
clients connected and subscriptions held (from the server's listener), and the SDK's own
"outbox for client ... full" notices (its log, which it throttles to one per 30 s: a notice says
that a client lost messages, not how many).

Read-only by construction: the server advertises no capability at all (no clientPublish,
parameters, services, connection graph or playback control), so the SDK refuses what a client
would send (a status error, or serviceCallFailure) before anything of ours sees it.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
EXTRA = "apu-gateway[foxglove]"
_OUTBOX_FULL = "outbox for client"


class SdkMissing(RuntimeError):
    """foxglove-sdk is not installed."""


def import_sdk():
    """The foxglove module, or SdkMissing naming the extra to install."""
    try:
        import foxglove
        import foxglove.websocket  # noqa: F401 (the server part; absent on some platforms)
    except ImportError as exc:
        raise SdkMissing(f"--foxglove needs the Foxglove SDK: pip install '{EXTRA}' ({exc})") from None
    return foxglove


@dataclass
class ServeCounts:
    """What the live view can count (the SDK's per-client drops are not exposed)."""
    served: int = 0              # messages handed to the server for a subscribed channel
    serve_errors: int = 0        # calls into the SDK that raised (the record still went to the log)
    clients: int = 0             # clients holding a subscription now (the SDK tells no bare connection)
    subscriptions: int = 0       # channel subscriptions held now, all clients
    outbox_full_notices: int = 0  # the SDK's "outbox full" notices (throttled: 1 per 30 s)


class _NoticeCounter(logging.Handler):
    """Counts the SDK's "outbox for client ... full" log records (a client is losing messages)."""

    def __init__(self, counts: ServeCounts):
        super().__init__(logging.INFO)
        self.counts = counts

    def emit(self, record: logging.LogRecord) -> None:
        if _OUTBOX_FULL in record.getMessage():
            self.counts.outbox_full_notices += 1


class _Listener:
    """The server's listener: counts subscriptions and clients, and lets a replay wait for one."""

    def __init__(self, counts: ServeCounts):
        self.counts = counts
        self.by_client: dict[int, int] = {}
        self.subscribed = threading.Event()
        self._lock = threading.Lock()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self.by_client[client.id] = self.by_client.get(client.id, 0) + 1
            self._update()
        self.subscribed.set()

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            n = self.by_client.get(client.id, 0) - 1
            if n > 0:
                self.by_client[client.id] = n
            else:
                self.by_client.pop(client.id, None)
            self._update()

    def _update(self) -> None:
        self.counts.subscriptions = sum(self.by_client.values())
        self.counts.clients = len(self.by_client)


class LiveViewServer:
    """foxglove-sdk's WebSocket server on its own Context (its channels are nobody else's)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, tls: tuple[bytes, bytes] | None = None,
                 name: str = "apugw", backlog: int | None = None):
        fox = import_sdk()
        self.foxglove = fox
        self.counts = ServeCounts()
        self.context = fox.Context()
        self.listener = _Listener(self.counts)
        self._notices = _NoticeCounter(self.counts)
        sdk_log = logging.getLogger("foxglove")
        if sdk_log.level == logging.NOTSET or sdk_log.level > logging.INFO:
            sdk_log.setLevel(logging.INFO)  # the outbox notice is an INFO record
        sdk_log.addHandler(self._notices)
        self.host = host
        self.tls = tls is not None
        kw = {} if tls is None else {"tls_cert": tls[0], "tls_key": tls[1]}
        try:
            self.server = fox.start_server(name=name, host=host, port=port, capabilities=[],
                                           supported_encodings=["json"], server_listener=self.listener,
                                           context=self.context, message_backlog_size=backlog, **kw)
        except Exception:
            sdk_log.removeHandler(self._notices)
            raise
        self.port = self.server.port

    @property
    def url(self) -> str:
        """The address to open in Foxglove (Open connection > Foxglove WebSocket)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'wss' if self.tls else 'ws'}://{host}:{self.port}"

    def app_url(self) -> str | None:
        """The app.foxglove.dev link that opens this server as a data source."""
        try:
            return self.server.app_url()
        except Exception:
            return None

    def wait_for_subscriber(self, timeout_s: float, settle_s: float = 0.5) -> bool:
        """Block until a client has subscribed (then `settle_s` more, for the rest of its panels'
        subscriptions), or `timeout_s`; True when one did."""
        if not self.listener.subscribed.wait(timeout_s):
            return False
        time.sleep(settle_s)
        return True

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Stop serving; False when the SDK had not finished within `timeout_s`.

        The SDK's stop waits until every client took its Close frame, which a client that stopped
        reading (a full TCP window) never does: the wait runs on a daemon thread, and the process
        goes on without it (at exit the SDK drops its runtime, which ends those connections)."""
        logging.getLogger("foxglove").removeHandler(self._notices)
        stopper = threading.Thread(target=self.server.stop, name="foxglove-stop", daemon=True)
        stopper.start()
        stopper.join(timeout_s)
        return not stopper.is_alive()
