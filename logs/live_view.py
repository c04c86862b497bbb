"""The live Foxglove view (``--foxglove [HOST:PORT]``): a flight's channels served as it flies.

A ``foxglove-sdk`` WebSocket server (``foxglove.start_server``, protocol
``foxglove.websocket.v1``; open it in Foxglove as "Foxglove WebSocket", ``ws://HOST:PORT``)
on its own ``foxglove.Context``, bound to 127.0.0.1 by default. Each channel of the flight's
MCAP (:class:`logs.recorder.McapRecorder`) is advertised with the same topic, JSON encoding and
JSON Schema as in the file, and every message the recorder writes is also handed to the server:
the same bytes, at the same log time. Commands without an MCAP (``tiltsil bridge``,
``tiltsil autopilot``) publish their vehicle state through :mod:`logs.live_state` into the same
channels.

Cost and back-pressure:

* Nobody connected or subscribed: :meth:`LiveView.publish_many` is one attribute test, and
  nothing is encoded for the view (the MCAP's bytes are reused). Which channels have a
  subscriber is tracked from the server's ``on_subscribe`` / ``on_unsubscribe`` callbacks.
* A subscriber: ``Channel.log`` puts the message in each subscribed client's queue and returns;
  the queue holds ``backlog`` messages per client and, when a viewer reads too slowly, the
  SDK drops its oldest data message (``message_backlog_size``). The flight loop never waits for
  a viewer. ``benchmarks/live_view.py`` states the cost per tick with 0 and 1 clients.

One view per process (:func:`start` / :func:`active` / :func:`stop`): the flight code picks up
the active view without being handed it.
"""

from __future__ import annotations

import threading

from tiltsil.errors import TiltsilError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: messages queued per client before the oldest is dropped (foxglove-sdk's message_backlog_size)
BACKLOG = 1024
#: topics written once (or rarely) whose messages a viewer that subscribes later must still get:
#: kept and re-sent to each new subscription (the WebSocket protocol has no latching)
LATCHED = ("/tf_static", "/mission", "/preflight")

_active: "LiveView | None" = None


def parse_address(text: str | None) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` (default 127.0.0.1:8765; port 0 = any free one)."""
    if text is None or text == "":
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = (text, str(DEFAULT_PORT)) if not text.isdigit() else (DEFAULT_HOST, text)
    host = host.strip("[]") or DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise TiltsilError(f"--foxglove {text!r}: expected HOST:PORT with a port 0..65535")
    return host, int(port)


class _Listener:
    """foxglove-sdk ServerListener: which channels have a subscriber (counted per client)."""

    def __init__(self, view: "LiveView"):
        self.view = view

    def on_subscribe(self, client, channel) -> None:
        self.view._subscribe(int(channel.id), +1)

    def on_unsubscribe(self, client, channel) -> None:
        self.view._subscribe(int(channel.id), -1)


class LiveView:
    """A foxglove-sdk WebSocket server carrying a flight log's channels."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "tiltsil", backlog: int = BACKLOG):
        import foxglove

        self._fg = foxglove
        self.ctx = foxglove.Context()
        self._lock = threading.Lock()
        self._subs: dict[int, int] = {}  # foxglove channel id -> subscriptions
        self._by_fg: dict[int, object] = {}  # foxglove channel id -> Channel
        self._by_topic: dict[str, object] = {}
        self._live: dict[int, object] = {}  # recorder channel id -> Channel, only while subscribed
        self._rec_of_fg: dict[int, int] = {}  # foxglove channel id -> recorder channel id
        self._topic_of_rec: dict[int, str] = {}
        self._schema_of: dict[str, tuple] = {}
        self.any = False  # some channel has a subscriber (the hot path's one test)
        self.published = 0
        self._latched_rec: set[int] = set()  # recorder channel ids of LATCHED topics
        self._latched: dict[str, list] = {}  # topic -> [(t_ns, data)]
        self._resend: set[int] = set()  # foxglove channel ids subscribed since their latched messages went out
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx, server_listener=_Listener(self),
                                                message_backlog_size=backlog)
        except Exception as e:  # noqa: BLE001 - the SDK raises its own error types (address in use, bad host)
            raise TiltsilError(f"--foxglove {host}:{port}: cannot serve ({e})") from None
        self.host, self.port = host, int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # ------------------------------------------------------------- channels
    def open(self, schemas: dict, channels: dict, epoch_ns: int = 0) -> None:
        """Advertise a log's channels: ``schemas`` {topic: (schema name, JSON Schema bytes)},
        ``channels`` {topic: the recorder's channel id}. A topic already advertised (the next
        flight of the same process) keeps its channel."""
        with self._lock:
            self._live.clear()
            self._rec_of_fg = {}
            self._latched.clear()
            self._latched_rec = {channels[t] for t in LATCHED if t in channels}
            self._topic_of_rec = {rid: t for t, rid in channels.items()}
            for topic, (name, data) in schemas.items():
                ch = self._by_topic.get(topic)
                if ch is not None and self._schema_of.get(topic) != (name, data):  # (another mission's /mission schema)
                    ch.close()
                    self._by_fg.pop(ch.id(), None)
                    self._subs.pop(ch.id(), None)
                    ch = None
                if ch is None:
                    ch = self._fg.Channel(topic, schema=self._fg.Schema(name=name, encoding="jsonschema", data=data), message_encoding="json",
                                          context=self.ctx)
                    self._by_topic[topic] = ch
                    self._by_fg[ch.id()] = ch
                    self._schema_of[topic] = (name, data)
                rid = channels.get(topic)
                if rid is not None:
                    self._rec_of_fg[ch.id()] = rid
                    if self._subs.get(ch.id(), 0) > 0:
                        self._live[rid] = ch
            self.any = bool(self._live) or any(v > 0 for v in self._subs.values())

    def channel(self, topic: str):
        """The view's channel of ``topic`` (None: not advertised)."""
        return self._by_topic.get(topic)

    def _subscribe(self, fg_id: int, delta: int) -> None:
        with self._lock:
            n = max(0, self._subs.get(fg_id, 0) + delta)
            self._subs[fg_id] = n
            rid = self._rec_of_fg.get(fg_id)
            if delta > 0 and self._by_fg.get(fg_id) is not None and self._by_fg[fg_id].topic() in LATCHED:
                self._resend.add(fg_id)
            if rid is not None:
                if n > 0:
                    self._live[rid] = self._by_fg[fg_id]
                else:
                    self._live.pop(rid, None)
            self.any = bool(self._live) or any(v > 0 for v in self._subs.values())

    def subscribed(self, topic: str) -> bool:
        ch = self._by_topic.get(topic)
        return ch is not None and self._subs.get(ch.id(), 0) > 0

    # ------------------------------------------------------------- messages
    def latch(self, topic: str, t_ns: int, data: bytes) -> None:
        """Keep a message of a :data:`LATCHED` topic for viewers that subscribe later (and send it now)."""
        self._latched.setdefault(topic, []).append((t_ns, data))
        self.publish_topic(topic, t_ns, data)

    def _flush_resend(self) -> None:
        with self._lock:
            todo, self._resend = self._resend, set()
        for fg_id in todo:
            ch = self._by_fg.get(fg_id)
            for t_ns, data in self._latched.get(ch.topic(), ()) if ch is not None else ():
                ch.base.log(data, t_ns)

    def publish(self, rec_channel: int, t_ns: int, data: bytes) -> None:
        """One message of the recorder's channel ``rec_channel`` (JSON bytes) at log time ``t_ns``."""
        if rec_channel in self._latched_rec:
            self._latched.setdefault(self._topic_of_rec[rec_channel], []).append((t_ns, data))
        if not self.any:
            return
        if self._resend:
            self._flush_resend()
        ch = self._live.get(rec_channel)
        if ch is not None:
            ch.base.log(data, t_ns)
            self.published += 1

    def publish_many(self, t_ns: int, items) -> None:
        """Several messages at one log time: ``items`` = [(recorder channel id, JSON bytes)]."""
        if not self.any:
            return
        if self._resend:
            self._flush_resend()
        live = self._live
        for rid, data in items:
            ch = live.get(rid)
            if ch is not None:
                ch.base.log(data, t_ns)
                self.published += 1

    def publish_topic(self, topic: str, t_ns: int, data: bytes) -> None:
        """A message by topic (the publishers without a recorder, :mod:`logs.live_state`)."""
        if self._resend:
            self._flush_resend()
        ch = self._by_topic.get(topic)
        if ch is not None and self._subs.get(ch.id(), 0) > 0:
            ch.base.log(data, t_ns)
            self.published += 1

    def close(self) -> None:
        """Close the channels, then stop the server (the channels are closed here, not whenever
        the garbage collector gets to them: a later view of the same process reuses their topics)."""
        self.any = False
        self._live = {}
        for ch in list(self._by_topic.values()):
            try:
                ch.close()
            except Exception:  # noqa: BLE001 - already closed
                pass
        self._by_topic.clear()
        self._by_fg.clear()
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001 - stopping twice / at interpreter exit
            pass


def start(address: str | None, name: str = "tiltsil") -> LiveView:
    """Start the process's live view (``--foxglove``) and make it :func:`active`."""
    global _active
    if _active is not None:
        return _active
    host, port = parse_address(address)
    _active = LiveView(host, port, name=name)
    return _active


def active() -> LiveView | None:
    """The process's live view, if ``--foxglove`` started one."""
    return _active


def stop() -> None:
    global _active
    if _active is not None:
        _active.close()
        _active = None
