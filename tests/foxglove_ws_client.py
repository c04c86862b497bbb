"""A minimal ``foxglove.websocket.v1`` client for the tests (the ``websockets`` package).

It speaks the protocol as Foxglove does: connects offering the subprotocols ``foxglove.sdk.v1``
(the name foxglove-sdk >= 0.x serves the protocol under; the installed SDK refuses any other
with HTTP 400, as foxglove_bridge 3.x does) and ``foxglove.websocket.v1`` (the same protocol under
its older name, foxglove/ws-protocol), reads ``serverInfo`` and ``advertise`` (JSON text frames), sends
``subscribe`` for the topics asked for, and decodes the binary Message Data frames
(opcode 0x01, u32 subscription id, u64 log time ns, payload; little-endian). Runs its event loop
in a thread so that a flight can run in the test's own thread meanwhile.
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time


SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


class FoxgloveClient:
    def __init__(self, url: str, topics=None, slow_s: float = 0.0):
        self.url = url
        self.want = None if topics is None else set(topics)
        self.slow_s = slow_s  # a slow viewer: pause after every message (its frames get dropped)
        self.channels: dict[int, dict] = {}  # channel id -> advertised channel
        self.subs: dict[int, int] = {}  # subscription id -> channel id
        self.messages: list = []  # (topic, log_time_ns, payload bytes)
        self.server_info: dict | None = None
        self.statuses: list = []
        self.subscribed = threading.Event()
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def start(self) -> "FoxgloveClient":
        self._th.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._th.join(timeout)

    def wait_subscribed(self, timeout: float = 30.0) -> None:
        if not self.subscribed.wait(timeout):
            raise AssertionError(f"no subscription within {timeout} s ({self.error!r})")

    def wait_for(self, pred, timeout: float = 60.0) -> None:
        """Wait until ``pred(self)`` holds (checked as messages arrive), with a timeout."""
        end = time.monotonic() + timeout
        while not pred(self):
            if self.error is not None:
                raise AssertionError(f"client failed: {self.error!r}")
            if time.monotonic() > end:
                raise AssertionError("timed out waiting on the live view")
            self._arrived.wait(0.5)
            self._arrived.clear()

    def by_topic(self, topic: str) -> list:
        return [(t, json.loads(p)) for tp, t, p in list(self.messages) if tp == topic]

    # ------------------------------------------------------------ the loop
    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # noqa: BLE001 - reported to the test
            self.error = e

    _arrived = threading.Event()

    async def _main(self) -> None:
        import websockets

        async with websockets.connect(self.url, subprotocols=list(SUBPROTOCOLS), max_size=None) as ws:
            self.subprotocol = ws.subprotocol
            assert ws.subprotocol in SUBPROTOCOLS, ws.subprotocol
            next_sub = 1
            while not self._stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), timeout=0.2)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, str):
                    m = json.loads(frame)
                    if m.get("op") == "serverInfo":
                        self.server_info = m
                    elif m.get("op") == "status":
                        self.statuses.append(m)
                    if m.get("op") == "status" and "unknown channel" in m.get("message", "").lower():
                        # a subscription that raced the server's own record of the advertisement:
                        # subscribe again (a fresh subscription id)
                        cid = int(m["message"].rsplit(":", 1)[1])
                        await asyncio.sleep(0.05)
                        self.subs = {k: v for k, v in self.subs.items() if v != cid}
                        self.subs[next_sub] = cid
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": next_sub, "channelId": cid}]}))
                        next_sub += 1
                    elif m.get("op") == "advertise":
                        new = []
                        for c in m["channels"]:
                            self.channels[c["id"]] = c
                            if self.want is None or c["topic"] in self.want:
                                new.append({"id": next_sub, "channelId": c["id"]})
                                self.subs[next_sub] = c["id"]
                                next_sub += 1
                        if new:
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                            if self.want is None or self.want <= {self.channels[c]["topic"] for c in self.subs.values()}:
                                self.subscribed.set()
                    continue
                if frame[0] == 0x01:
                    sub, t_ns = struct.unpack_from("<IQ", frame, 1)
                    ch = self.channels[self.subs[sub]]
                    self.messages.append((ch["topic"], t_ns, bytes(frame[13:])))
                    self._arrived.set()
                    if self.slow_s:
                        await asyncio.sleep(self.slow_s)  # (a deliberately slow viewer)
