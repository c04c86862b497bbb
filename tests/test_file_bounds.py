"""Issue 16 §4's reproducers, each a regression test: every number, string and nesting from a
file is bounded and refused in one line (exit 2, never a traceback) before anything runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tiltsil.app.cli import main
from tiltsil.bounds import MAX_DEPTH, MAX_FILE_BYTES, MAX_TEXT, Bound, check_depth, show
from tiltsil.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
MISSION = (ROOT / "missions" / "paper" / "pil_beta61.toml").read_text()
VEHICLE = (ROOT / "configs" / "paper_pil.toml").read_text()


def one_line_error(code: int, err: str, *needles: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("tiltsil: error:"), err
    assert "Traceback" not in err and len(lines[0]) < 500
    for n in needles:
        assert n in lines[0], (n, lines[0])


def fly_file(tmp_path: Path, text: str, capsys) -> tuple[int, str, Path]:
    m = tmp_path / "m.toml"
    m.write_text(text)
    out = tmp_path / "out"
    code = main(["fly", str(m), "--out", str(out), "--no-plots"])
    return code, capsys.readouterr().err, out


def _sub(old: str, new: str) -> str:
    assert old in MISSION, old
    return MISSION.replace(old, new, 1)


@pytest.mark.parametrize("text, needles", [
    (_sub('kind = "hold"              #', 'kind = []  #'), ("steps[2]", "kind = []", "unknown step kind")),
    (_sub('kind = "hold"              #', 'kind = { a = 1 }  #'), ("steps[2]", "kind = {'a': 1}", "unknown step kind")),
    (_sub("duration_limit_s = 90", "duration_limit_s = 1e308"), ("duration_limit_s = 1e+308", "outside (0, 86400] s")),
    (_sub("seconds = 8.0", "seconds = 1e308"), ("steps[2] (hold): seconds = 1e+308", "outside [0, 86400] s")),
    (_sub("duration_s = 5.0", "duration_s = 1e308"), ("steps[0] (attitude_ramp): duration_s = 1e+308",)),
    (_sub("seed = 1", "seed = 18446744073709551616"), ("seed = 18446744073709551616", "64-bit")),
    (_sub("[rates]", "[wind]\nvelocity_ned_m_s = [1e308, 0, 0]\n[rates]"), ("wind.velocity_ned_m_s[0] = 1e+308", "outside [-50, 50] m/s")),
    (_sub("[rates]", "[wind]\ngust_std_m_s = 1e308\n[rates]"), ("wind.gust_std_m_s = 1e+308", "outside [0, 30] m/s")),
    (_sub("position_ned_m = [10.0, 10.0, -5.0]", "position_ned_m = [1e308, 10.0, -5.0]"), ("steps[3] (goto): position_ned_m[0] = 1e+308",)),
    (_sub("position_ned_m = [10.0, 10.0, -5.0]", "position_ned_m = [10.0, 10.0, 1e308]"), ("position_ned_m[2] = 1e+308", "not below the ground")),
    (_sub('description = "', 'description = "' + "x" * (MAX_TEXT + 1)), ("description = 'xxx", "too long")),
    (_sub("seed = 1", "seed = " + "9" * 5000), ("not valid TOML", "4300")),
    (_sub("[rates]", "[wind]\nturbulence = \"karman\"\n[rates]"), ("wind.turbulence = 'karman'", "gauss_markov, dryden")),
])
def test_mission_reproducers_are_one_line(tmp_path, capsys, text, needles):
    code, err, out = fly_file(tmp_path, text, capsys)
    one_line_error(code, err, *needles)
    assert not out.exists() or not any(out.iterdir())  # nothing written, no .mcap.part left


def test_huge_seed_leaves_no_part_file(tmp_path, capsys):
    code, err, out = fly_file(tmp_path, _sub("seed = 1", "seed = 18446744073709551616"), capsys)
    one_line_error(code, err, "seed")
    assert not list(tmp_path.rglob("*.part"))


def test_the_largest_seed_flies_and_records(tmp_path, capsys):
    """2^63 - 1 is accepted by the file and by the recorder (the log's JSON and metadata)."""
    code, err, out = fly_file(tmp_path, _sub("seed = 1", f"seed = {2**63 - 1}").replace("duration_limit_s = 90", "duration_limit_s = 0.5"), capsys)
    assert code in (0, 1), err  # a 0.5 s flight does not finish its mission: verdict, not an error
    assert "Traceback" not in err and list(out.glob("*.mcap")) and not list(out.rglob("*.part"))


@pytest.mark.parametrize("opener, closer", [("[", "]"), ("{a = ", "}")])
def test_deeply_nested_toml_is_one_line(tmp_path, capsys, opener, closer):
    deep = 100_000
    code, err, _ = fly_file(tmp_path, MISSION + "\nx = " + opener * deep + "1" + closer * deep + "\n", capsys)
    one_line_error(code, err, "nested deeper than")


def test_nesting_just_over_the_limit_is_refused_by_the_walk():
    d: list = [1]
    for _ in range(MAX_DEPTH):
        d = [d]
    with pytest.raises(ConfigError, match="nested deeper than"):
        check_depth({"x": d}, "f.toml")
    check_depth({"x": [[1]]}, "f.toml")


def test_a_10_mb_file_is_refused_unread(tmp_path, capsys):
    code, err, _ = fly_file(tmp_path, _sub('description = "', 'description = "' + "x" * 10_000_000), capsys)
    one_line_error(code, err, f"larger than {MAX_FILE_BYTES} bytes")


@pytest.mark.parametrize("key", ["gyro_noise_density", "accel_noise_density", "mag_noise_density", "gps_horizontal_sigma_m"])
def test_sensor_noise_1e308_is_refused(tmp_path, capsys, key):
    assert "[sensors]" not in VEHICLE
    v = tmp_path / "v.toml"
    v.write_text(VEHICLE + f"\n[sensors]\n{key} = 1e308\n")
    code = main(["envelope", "check", "--config", str(v), "--phi", "0", "--theta", "0"])
    one_line_error(code, capsys.readouterr().err, f"sensors.{key} = 1e+308", "implausible, outside")


def test_campaign_of_a_billion_cases_is_refused_up_front(tmp_path, capsys):
    """`seed = { start = 1, stop = 1000000000 }` was a MemoryError at 2.6 GB; now one line that
    states the count, before any case is built."""
    import tracemalloc

    p = tmp_path / "c.toml"
    p.write_text('name = "big"\nkind = "flight"\nmission = "pil_beta61"\n[axes]\nseed = { start = 1, stop = 1000000000 }\n')
    tracemalloc.start()
    code = main(["campaign", "run", str(p), "--out", str(tmp_path / "o")])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    one_line_error(code, capsys.readouterr().err, "1,000,000,000 cases", "maximum of 100,000", "--max-cases")
    assert peak < 50e6, peak
    assert not (tmp_path / "o").exists()


def test_a_large_campaign_is_lazy(tmp_path):
    """With --max-cases raised, a 10^8-case grid is a lazy sequence: its length, any case and a
    stream of the first few cost kilobytes, not gigabytes."""
    import tracemalloc

    from tiltsil.campaigns.spec import load_campaign

    p = tmp_path / "c.toml"
    p.write_text('name = "big"\nkind = "flight"\nmission = "pil_beta61"\n[axes]\nseed = { start = 1, stop = 10000 }\n'
                 'beta_deg = { start = 0.0, stop = 89.99, step = 0.01 }\n')
    tracemalloc.start()
    c = load_campaign(p, max_cases=100_000_000)
    n = len(c.cases)
    last = c.cases[n - 1]
    first = [x.point for x, _ in zip(c.cases, range(3))]
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert n == 10_000 * 9000
    assert last.point == {"seed": 10000, "beta_deg": 89.99} and first[1] == {"seed": 1, "beta_deg": 0.01}
    assert peak < 20e6, peak


def test_a_campaign_axis_beyond_the_schema_is_refused_before_running(tmp_path, capsys):
    p = tmp_path / "c.toml"
    for vals, needles in (("[0.0, 1e6]", ("axes.wind_mean_m_s = 1000000.0", "outside [-50, 50] m/s")),
                          ("[0.0, 1e308]", ("axes.wind_mean_m_s.values[1] = 1e+308", "outside"))):
        p.write_text(f'name = "w"\nkind = "flight"\nmission = "pil_beta61"\n[axes]\nwind_mean_m_s = {{ values = {vals} }}\n')
        code = main(["campaign", "run", str(p), "--out", str(tmp_path / "o")])
        one_line_error(code, capsys.readouterr().err, *needles)
        assert not (tmp_path / "o").exists()


def test_bound_messages():
    b = Bound(0.0, 10.0, lo_open=True, unit="s", hint="minutes?")
    assert b.check("k", 3) == 3.0 and isinstance(b.check("k", 3), float)
    for v, msg in ((0, "k = 0: must be > 0 (s)"), (11, "k = 11: outside (0, 10] s; minutes?"), (float("nan"), "k = nan: must be finite"),
                   ("x", "k = 'x': expected a number (s)"), (True, "k = True: expected a number"), (10**400, "outside")):
        with pytest.raises(ConfigError) as ei:
            b.check("k", v)
        assert msg in str(ei.value), (v, str(ei.value))
    assert show(10**5000).startswith("<integer of") and len(show("y" * 10**6)) <= 40


def test_cli_reproducers_never_traceback_in_a_subprocess(tmp_path):
    """The user's view: the real command, a fresh process (exit 2, one line, nothing on stdout)."""
    m = tmp_path / "m.toml"
    m.write_text(_sub('kind = "hold"              #', 'kind = []  #'))
    r = subprocess.run([sys.executable, "-m", "tiltsil", "fly", str(m), "--out", str(tmp_path / "o"), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    one_line_error(r.returncode, r.stderr, "kind = []")
