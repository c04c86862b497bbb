"""Read a tiltsil MCAP flight log back: summary, pre-flight check, events, plots.

Works on finished logs and on logs of interrupted flights (the recorder always finishes the
file); a log without ``/summary`` (interrupted) gets its figures recomputed from
``/telemetry``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tiltsil.errors import TiltsilError

from .metrics import SLICES, FlightData, flight_figures


class LogError(TiltsilError):
    pass


def read_log(path: str | Path) -> dict:
    """Decode a log into ``{"mission", "preflight", "summary", "status", "events", "data",
    "topics"}`` (``data``: a :class:`FlightData` rebuilt from ``/telemetry``)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such log file")
    out: dict = {"mission": None, "preflight": None, "summary": None, "status": None, "events": [], "topics": {}}
    rows: list = []
    fields = None
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                topic = channel.topic
                out["topics"][topic] = out["topics"].get(topic, 0) + 1
                if topic not in ("/mission", "/preflight", "/summary", "/mission/status", "/mission/events", "/telemetry"):
                    continue
                msg = json.loads(message.data)
                if topic == "/mission":
                    out["mission"] = msg
                    fields = msg.get("telemetry_fields")
                elif topic == "/preflight":
                    out["preflight"] = msg
                elif topic == "/summary":
                    out["summary"] = msg
                elif topic == "/mission/status":
                    out["status"] = msg
                elif topic == "/mission/events":
                    out["events"].append(msg)
                else:
                    rows.append(msg["row"])
    except (McapError, ValueError, OSError, KeyError) as e:
        raise LogError(f"{p}: not a readable tiltsil MCAP log ({type(e).__name__}: {e})") from None
    if out["mission"] is None:
        raise LogError(f"{p}: no /mission message (not a tiltsil flight log)")
    data = FlightData(len(rows) + 1)
    if rows and fields:
        arr = np.array([[np.nan if x is None else x for x in r] for r in rows], dtype=float)
        cols = np.concatenate([np.arange(SLICES[f].start, SLICES[f].stop) for f in fields])
        for r in arr:
            row = data.row()
            row[cols] = r
    out["data"] = data
    return out


def _margins(log: dict, path: Path) -> np.ndarray:
    from mcap.reader import make_reader

    ts, ms = [], []
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/envelope"], log_time_order=True):
            m = json.loads(message.data)
            ts.append(message.log_time * 1e-9)
            ms.append(m["margin"] if isinstance(m["margin"], (int, float)) else -np.inf)
    return np.array(ts), np.array(ms, dtype=float)


def replay(path: str | Path, out_dir: str | Path | None = None, plots: bool = True) -> dict:
    """Summary of a log (+ plots into ``out_dir``, default next to the log)."""
    p = Path(path)
    log = read_log(p)
    data: FlightData = log["data"]
    # put the envelope margin back into the rows (nearest telemetry row)
    if data.n:
        t_m, m = _margins(log, p)
        if len(t_m):
            idx = np.clip(np.searchsorted(data["t"], t_m), 0, data.n - 1)
            data.raw[idx, SLICES["margin"].start] = m
    summary = log["summary"]
    recomputed = False
    if summary is None and data.n:
        rates = log["mission"].get("rates", {})
        period = 1.0 / float(rates.get("record_hz", 50.0))
        summary = {k: v for k, v in flight_figures(data, period).items()}
        summary["note"] = "recomputed from /telemetry at the record rate (no /summary: flight did not finish)"
        recomputed = True
    res = {
        "log": str(p),
        "mission": log["mission"]["name"],
        "vehicle": log["mission"]["vehicle"],
        "status": (log["status"] or {}).get("status"),
        "status_detail": (log["status"] or {}).get("detail"),
        "summary": summary,
        "summary_recomputed": recomputed,
        "preflight": log["preflight"],
        "events": log["events"],
        "topics": log["topics"],
        "telemetry_rows": data.n,
        "plots": [],
    }
    if plots and data.n:
        from .plots import make_plots

        od = Path(out_dir) if out_dir is not None else p.parent
        lim = log["mission"].get("max_thrust_to_weight")
        res["plots"] = [str(x) for x in make_plots(data, od, f"{res['mission']}_replay", title=f"{res['mission']} (replay)", limit=lim)]
    return res
