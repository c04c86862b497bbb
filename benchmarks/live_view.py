"""Cost per control tick of the live Foxglove view (``--foxglove``), with 0 and 1 clients.

    python benchmarks/live_view.py [MISSION.toml] [--repeat N] [--json] [--smoke]

Flies MISSION (default missions/paper/pil_beta61.toml) in-process, recording its MCAP, three
ways in the same run (best of ``--repeat`` each, after one warm-up flight):

* ``no view``: no ``--foxglove`` (the recorder's one ``live is None`` test);
* ``view, 0 clients``: the foxglove-sdk server running, nobody connected;
* ``view, 1 client``: one ``foxglove.websocket.v1`` client (``websockets``, a separate process:
  ``--client URL``) subscribed to every channel.

For each: the CPU time spent inside the view's calls (``LiveView.publish`` /
``publish_many``) per control tick, and the flight's wall time per control tick (the whole
loop: physics, controller, recording; noisy on a loaded machine), and for the client the
messages it received.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine, machine_line  # noqa: E402


def _client(url: str) -> int:
    """A foxglove.websocket.v1 client subscribing to everything; prints the count at EOF of stdin."""
    import asyncio
    import threading

    got = {"n": 0, "subscribed": 0}
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()

    async def main():
        import websockets

        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], max_size=None) as ws:
            sub = 1
            while not stop.is_set():
                try:
                    f = await asyncio.wait_for(ws.recv(), timeout=0.2)
                except asyncio.TimeoutError:
                    continue
                if isinstance(f, str):
                    m = json.loads(f)
                    if m.get("op") == "advertise":
                        subs = [{"id": sub + i, "channelId": c["id"]} for i, c in enumerate(m["channels"])]
                        sub += len(subs)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        got["subscribed"] += len(subs)
                        print(f"subscribed {got['subscribed']}", flush=True)
                elif f[0] == 1:
                    got["n"] += 1

    asyncio.run(main())
    print(json.dumps(got), flush=True)
    return 0


def _fly(mission, out: Path) -> tuple[float, int]:
    from tiltsil.missions.runner import fly

    t0 = time.perf_counter()
    r = fly(mission, out, plots=False)
    wall = time.perf_counter() - t0
    ticks = int(round(r.summary.flight_time_s * mission.rates.control_hz))
    return wall, max(1, ticks)


def _timed(view) -> dict:
    """Wrap the view's publish calls with a CPU-time accumulator."""
    acc = {"s": 0.0, "calls": 0}
    pub, many = view.publish, view.publish_many

    def publish(*a):
        t = time.thread_time()
        pub(*a)
        acc["s"] += time.thread_time() - t
        acc["calls"] += 1

    def publish_many(*a):
        t = time.thread_time()
        many(*a)
        acc["s"] += time.thread_time() - t
        acc["calls"] += 1

    view.publish, view.publish_many = publish, publish_many
    return acc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?", default=str(ROOT / "missions" / "paper" / "pil_beta61.toml"))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="a 3 s flight, one repeat")
    ap.add_argument("--client", metavar="URL", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.client:
        return _client(a.client)
    m = machine()
    print(machine_line(m))
    from tiltsil.logs import live_view
    from tiltsil.missions.schema import load_mission

    if a.smoke:
        tmp = Path(tempfile.mkdtemp())
        (tmp / "s.toml").write_text('name = "s"\nvehicle = "paper_pil"\nduration_limit_s = 20\n[[steps]]\nkind = "takeoff"\naltitude_m = 1.0\n'
                                    '[[steps]]\nkind = "hold"\nseconds = 1.0\n')
        a.mission, a.repeat = str(tmp / "s.toml"), 1
    mission = load_mission(a.mission)
    res: dict = {"machine": m, "mission": mission.name}
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        _fly(mission, out / "warm")
        best = min((_fly(mission, out / f"none{k}") for k in range(a.repeat)), key=lambda x: x[0])
        res["no_view"] = {"flight_wall_us_per_tick": best[0] / best[1] * 1e6, "ticks": best[1]}
        view = live_view.start("127.0.0.1:0")
        try:
            acc = _timed(view)
            runs = []
            for k in range(a.repeat):
                acc["s"], acc["calls"] = 0.0, 0
                w, n = _fly(mission, out / f"zero{k}")
                runs.append((w, n, acc["s"], acc["calls"]))
            w, n, s, calls = min(runs)
            res["view_0_clients"] = {"flight_wall_us_per_tick": w / n * 1e6, "view_cpu_us_per_tick": s / n * 1e6, "view_calls": calls}
            cl = subprocess.Popen([sys.executable, __file__, "--client", view.url], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            try:
                _fly(mission, out / "adv")  # (advertises the channels; the client subscribes)
                line = cl.stdout.readline()
                end = time.monotonic() + 60
                while not view.subscribed("/tf") and time.monotonic() < end:
                    time.sleep(0.05)
                runs = []
                for k in range(a.repeat):
                    acc["s"], acc["calls"] = 0.0, 0
                    p0 = view.published
                    w, n = _fly(mission, out / f"one{k}")
                    runs.append((w, n, acc["s"], acc["calls"], view.published - p0))
                w, n, s, calls, sent = min(runs)
            finally:
                cl.stdin.close()
                tail = cl.stdout.read()
                cl.wait(timeout=30)
            got = json.loads(tail.strip().splitlines()[-1]) if tail.strip() else {}
            res["view_1_client"] = {"flight_wall_us_per_tick": w / n * 1e6, "view_cpu_us_per_tick": s / n * 1e6, "view_calls": calls,
                                    "messages_sent_per_flight": sent, "client_received_total": got.get("n"), "client": line.strip()}
        finally:
            live_view.stop()
    if a.json:
        print(json.dumps(res))
    else:
        print(f"mission {res['mission']}, {res['no_view']['ticks']} control ticks per flight (best of {a.repeat})")
        print(f"  no view:          flight {res['no_view']['flight_wall_us_per_tick']:.1f} us/tick")
        z, o = res["view_0_clients"], res["view_1_client"]
        print(f"  view, 0 clients:  flight {z['flight_wall_us_per_tick']:.1f} us/tick; in the view's calls {z['view_cpu_us_per_tick']:.3f} us/tick")
        print(f"  view, 1 client:   flight {o['flight_wall_us_per_tick']:.1f} us/tick; in the view's calls {o['view_cpu_us_per_tick']:.3f} us/tick "
              f"({o['messages_sent_per_flight']} messages sent per flight)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
