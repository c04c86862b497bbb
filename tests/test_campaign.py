"""Campaigns on real Dask clusters: an embedded LocalCluster, and real ``dask scheduler`` +
``dask worker`` processes on loopback (free ports, started and stopped here)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tiltsil.campaigns.engine import finished_rows, merge_results, run_cases
from tiltsil.campaigns.spec import load_campaign
from tiltsil.missions.runner import fly
from tiltsil.missions.schema import load_mission

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"
DASK = Path(sys.executable).parent / "dask"


def _mission_text(beta: float, hold_s: float) -> str:
    return (f'vehicle = "{PIL}"\nname = "tiny"\nseed = 1\nduration_limit_s = 30\n'
            f'[[steps]]\nkind = "attitude_ramp"\nbeta_deg = {beta}\ntrigger_z_m = -1.0\nduration_s = 1.0\n'
            f'[[steps]]\nkind = "takeoff"\naltitude_m = 1.5\n[[steps]]\nkind = "hold"\nseconds = {hold_s}\n')


def _campaign(tmp_path: Path, axes: str, hold_s: float = 1.0) -> Path:
    (tmp_path / "tiny.toml").write_text(_mission_text(10.0, hold_s))
    p = tmp_path / "c.toml"
    p.write_text(f'name = "t"\nkind = "flight"\nmission = "tiny.toml"\ntimeout_s = 300\n[axes]\n{axes}\n')
    return p


_WALL = ("wall_time_s", "realtime_factor")


@pytest.fixture(scope="module")
def local_client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0")
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()


def test_grid_rows_equal_cases_flown_one_by_one_resume_and_crash(tmp_path, local_client):
    c = load_campaign(_campaign(tmp_path, "beta_deg = { values = [5.0, 20.0] }\nseed = { values = [1, 2] }"))
    assert [x.point for x in c.cases] == [{"beta_deg": 5.0, "seed": 1}, {"beta_deg": 5.0, "seed": 2}, {"beta_deg": 20.0, "seed": 1},
                                          {"beta_deg": 20.0, "seed": 2}]
    out = tmp_path / "out"
    st = run_cases(c.cases, out, client=local_client, extra={3: {"crash": "boom in case 3"}})
    assert (st.done, st.failed, st.skipped) == (4, 1, 0)
    rows = {r["case"]: r for r in finished_rows(out)}
    assert rows[3]["status"] == "error" and "boom in case 3" in rows[3]["error"]  # recorded, not fatal
    assert len({r["worker"] for r in rows.values()}) >= 1
    for i in range(3):  # the same case flown here, from its own mission file (no campaign code)
        pt = c.cases[i].point
        f = tmp_path / f"one{i}.toml"
        f.write_text(_mission_text(pt["beta_deg"], 1.0))
        ref = fly(load_mission(f, seed=pt["seed"]), None, plots=False, record=False).summary.to_dict()
        r = rows[i]
        assert r["status"] == "ok"
        for k, v in ref.items():
            if k in _WALL or k in ("mission",):
                continue
            got = r[k]
            want = json.dumps(v) if isinstance(v, (list, dict)) else (float(v) if v in ("inf", "-inf") else v)
            assert got == want or (got != got and want != want), (i, k, got, want)
    # resume: nothing finished is re-run; the failed case only with retry_failed
    st2 = run_cases(c.cases, out, client=local_client)
    assert (st2.done, st2.skipped) == (0, 4)
    st3 = run_cases(c.cases, out, client=local_client, retry_failed=True)
    assert (st3.done, st3.failed, st3.skipped) == (1, 0, 3)
    merged = merge_results(out)
    import pyarrow.parquet as pq

    t = pq.read_table(merged).to_pylist()
    assert [r["case"] for r in t] == [0, 1, 2, 3] and all(r["status"] == "ok" for r in t)


def test_partial_run_resumes_where_it_stopped(tmp_path, local_client):
    c = load_campaign(_campaign(tmp_path, "seed = { values = [1, 2, 3] }"))
    out = tmp_path / "out"
    run_cases(c.cases[:2], out, client=local_client)  # as if Ctrl-C came after two cases
    st = run_cases(c.cases, out, client=local_client)
    assert (st.done, st.skipped) == (1, 2)
    assert sorted(r["case"] for r in finished_rows(out)) == [0, 1, 2]


def _start_scheduler(env) -> tuple[subprocess.Popen, str]:
    """``dask scheduler`` on a free loopback port; returns (process, address) once it prints
    its address (read from its log, a blocking read: no sleeping)."""
    import threading

    p = subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address", "127.0.0.1:0"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    guard = threading.Timer(300, p.kill)  # a scheduler that never starts fails the test, not hangs it
    guard.start()
    addr = None
    for line in p.stderr:
        if "Scheduler at:" in line:
            addr = line.split("Scheduler at:")[1].strip()
            break
    guard.cancel()
    if addr is None:
        raise RuntimeError(f"dask scheduler exited ({p.poll()}) without an address")
    threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()  # keep its log pipe drained
    return p, addr


def test_real_scheduler_and_workers_killed_worker_loses_no_case(tmp_path):
    from distributed import Client

    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "5"}
    sched, addr = _start_scheduler(env)
    procs = [sched]
    try:
        for name in ("wa", "wb"):
            procs.append(subprocess.Popen([str(DASK), "worker", addr, "--nthreads", "1", "--no-nanny", "--name", name, "--host", "127.0.0.1",
                                           "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        client = Client(addr, timeout="60s")
        client.wait_for_workers(2, timeout=300)
        c = load_campaign(_campaign(tmp_path, "seed = { values = [1, 2, 3, 4, 5, 6, 7, 8] }", hold_s=8.0))
        killed = {}

        def on_row(row, st):  # mid-campaign: the first case is in, the others running or queued
            if not killed:
                victim = procs[1] if row["worker"] != "wa" else procs[2]
                victim.send_signal(signal.SIGKILL)
                victim.wait()
                killed["name"] = "wb" if victim is procs[2] else "wa"

        st = run_cases(c.cases, tmp_path / "out", client=client, on_row=on_row)
        rows = finished_rows(tmp_path / "out")
        assert killed and st.done == 8
        assert sorted(r["case"] for r in rows) == list(range(8))
        assert all(r["status"] == "ok" for r in rows), [r.get("error") for r in rows]
        assert sum(1 for r in rows if r["worker"] != killed["name"]) >= 7  # the survivor flew the rest
        client.close()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_cli_campaign_envelope_json(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('name = "e"\nkind = "envelope"\nvehicle = "paper_pil"\n[axes]\nthrust_limit = { values = [0.5, 0.6] }\n')
    r = subprocess.run([sys.executable, "-m", "tiltsil", "campaign", "run", str(p), "--out", str(tmp_path / "o"), "--workers", "1", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["finished"] == 2 and res["failed"] == 0
    rows = sorted(finished_rows(tmp_path / "o"), key=lambda r: r["case"])
    # the paper's envelope: 61.13 deg on the diagonal at F_max = 0.5 m g (Fig. 1); more thrust, more attitude
    assert rows[0]["max_attitude_deg"] == pytest.approx(61.1, abs=0.3)
    assert rows[1]["max_attitude_deg"] > rows[0]["max_attitude_deg"]
    assert (tmp_path / "o" / "summary.md").is_file() and (tmp_path / "o" / "distributions.png").is_file()


def test_bad_campaign_is_one_line_exit_2(tmp_path):
    p = tmp_path / "b.toml"
    p.write_text('kind = "flight"\nmission = "pil_beta61"\n[axes]\nwingspan = { values = [1] }\n')
    r = subprocess.run([sys.executable, "-m", "tiltsil", "campaign", "run", str(p), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "axes.wingspan" in r.stderr and "Traceback" not in r.stderr


def test_sigterm_keeps_finished_cases_and_a_rerun_completes(tmp_path):
    """Ctrl-C / SIGTERM mid-campaign: the finished cases are on disk (an atomic Parquet part);
    the re-run flies only the rest."""
    import time

    c = _campaign(tmp_path, "seed = { values = [1, 2, 3, 4, 5, 6] }", hold_s=8.0)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "tiltsil", "campaign", "run", str(c), "--out", str(out), "--workers", "1", "--json"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not list((out / "parts").glob("part-*.parquet")) if (out / "parts").is_dir() else True:  # the first rows are written
        assert p.poll() is None and time.monotonic() - t0 < 600, "no results written"
        time.sleep(0.05)  # polling the observable condition (a results file), not synchronising
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=300)
    kept = finished_rows(out)
    assert 1 <= len(kept) <= 6 and all(r["status"] == "ok" for r in kept), err[-500:]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    res = json.loads(r.stdout)
    assert r.returncode == 0 and res["finished"] == 6 and res["skipped"] == len(kept) and res["ran"] == 6 - len(kept)
