"""``tiltsil envelope``: the feasibility envelope of §III and §V from the command line.

    tiltsil envelope grid          --config FILE [--out DIR] [--vertices paper|tight] [--method fast|cvxpy] [--json]
    tiltsil envelope max-attitude  --config FILE [--out DIR] [--vertices ...] [--method ...] [--json]
    tiltsil envelope min-thrust    --config FILE [--out DIR] [--method ...] [--json]
    tiltsil envelope disturbance   --config FILE [--out DIR] [--d VALUE] [--wind-reading axis|paper|printed]
                                   [--wind M_S] [--method ...] [--json]
    tiltsil envelope check         --config FILE --phi DEG --theta DEG [--vertices ...] [--method ...] [--json]
    tiltsil envelope report        --config FILE [--out DIR] [...]

Tables go to stdout, progress (rich) to stderr; with ``--json`` stdout carries exactly one JSON
object (non-finite numbers as ``null``). Bad input raises :class:`~tiltsil.errors.TiltsilError`
(one line, exit 2). Output files are written atomically.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys

from tiltsil.errors import TiltsilError

_VERTICES = ("paper", "tight")
_METHODS = ("fast", "cvxpy")


def _number(name: str, text: str, lo: float | None = None, hi: float | None = None) -> float:
    try:
        x = float(text)
    except (TypeError, ValueError):
        raise TiltsilError(f"{name} {text!r}: expected a number") from None
    if not math.isfinite(x):
        raise TiltsilError(f"{name} {text!r}: expected a finite number")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise TiltsilError(f"{name} {text!r}: out of range [{lo:g}, {hi:g}]" if hi is not None
                           else f"{name} {text!r}: must be >= {lo:g}")
    return x


def _choice(name: str, value: str, choices) -> str:
    if value not in choices:
        raise TiltsilError(f"{name} {value!r}: expected one of {', '.join(choices)}")
    return value


def _load(args):
    from tiltsil.config import load_vehicle
    from tiltsil.paths import check_out_dir

    if not args.config:
        raise TiltsilError("--config FILE is required (e.g. configs/paper_pil.toml)")
    _choice("--vertices", args.vertices, _VERTICES)
    _choice("--method", args.method, _METHODS)
    if getattr(args, "out", None):
        check_out_dir(args.out)  # before any computing
    return load_vehicle(args.config)


# The strongest gusts measured near the ground are ~100 m/s; a larger "wind" is a unit slip.
_WIND_MAX_M_S = 150.0


def _wind(args, cfg) -> float:
    """``--wind`` in m/s, refused (naming ``--wind``) when absurd or when its disturbance bound
    under ``--wind-reading`` is not finite."""
    from .disturbance import wind_to_d

    wind = _number("--wind", args.wind, lo=0.0, hi=_WIND_MAX_M_S)
    d = float(wind_to_d(cfg, wind, args.wind_reading))
    if not math.isfinite(d):
        raise TiltsilError(f"--wind {args.wind!r}: gives a non-finite disturbance bound ({d}) under "
                           f"--wind-reading {args.wind_reading}")
    return wind


@contextlib.contextmanager
def _progress(args, label: str):
    """A rich progress bar on stderr; yields a ``progress(done, total)`` callback."""
    if getattr(args, "json", False) and not sys.stderr.isatty():
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=True) as prog:
        tasks = {}

        def cb(done, total, _label=label):
            if _label not in tasks:
                tasks[_label] = prog.add_task(_label, total=total)
            prog.update(tasks[_label], completed=done, total=total)

        yield cb


def _emit(args, result: dict, rows: list[tuple[str, str]], title: str, files=()) -> int:
    from .report import json_safe

    if args.json:
        sys.stdout.write(json.dumps(json_safe(result), sort_keys=False) + "\n")
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, show_header=True)
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k, v in rows:
        t.add_row(k, v)
    con = Console()
    con.print(t)
    for f in files:
        con.print(f"wrote {f}")
    return 0


def _fmt(x, nd=6):
    if x is None:
        return "non-finite (null)"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "inf" if x > 0 else ("-inf" if x < 0 else "nan")
        return f"{x:.{nd}f}"
    return str(x)


# ---------------------------------------------------------------- commands
def cmd_grid(args) -> int:
    from .report import run_grid

    cfg = _load(args)
    with _progress(args, "grid rows") as cb:
        res, files, _ = run_grid(cfg, out=args.out, vertices=args.vertices, method=args.method, progress=cb,
                                 figures=not args.no_plots)
    rows = [(k, _fmt(v)) for k, v in res.items()]
    return _emit(args, res, rows, f"{cfg.name}: feasible set (Algorithm 1)", files)


def cmd_max_attitude(args) -> int:
    from .report import run_max_attitude

    cfg = _load(args)
    with _progress(args, "SCA runs (q, j)") as cb:
        res, files, _ = run_max_attitude(cfg, out=args.out, vertices=args.vertices, method=args.method, progress=cb,
                                         figures=not args.no_plots)
    rows = [(k, _fmt(v)) for k, v in res.items()]
    return _emit(args, res, rows, f"{cfg.name}: largest |phi| = |theta| (SCA, eqs. (25)-(30))", files)


def cmd_min_thrust(args) -> int:
    from .report import run_min_thrust

    cfg = _load(args)
    with _progress(args, "min thrust") as cb:
        res, files, _ = run_min_thrust(cfg, out=args.out, method=args.method, progress=cb,
                                       figures=not args.no_plots)
    rows = [(k, _fmt(v, 4)) for k, v in res.items()]
    return _emit(args, res, rows, f"{cfg.name}: minimum thrust-to-weight (eqs. (51)-(52))", files)


def cmd_disturbance(args) -> int:
    from .disturbance import WIND_READINGS
    from .report import run_disturbance

    cfg = _load(args)
    _choice("--wind-reading", args.wind_reading, tuple(WIND_READINGS))
    d = None if args.d is None else _number("--d", args.d, lo=0.0)
    wind = _wind(args, cfg)
    with _progress(args, "disturbance") as cb:
        res, files, _ = run_disturbance(cfg, out=args.out, vertices=args.vertices, method=args.method, d=d,
                                        reading=args.wind_reading, wind_m_s=wind, progress=cb,
                                        figures=not args.no_plots)
    rows = []
    for k, v in res.items():
        if isinstance(v, dict):
            rows += [(f"{k}[{kk}]", _fmt(vv, 4)) for kk, vv in v.items()]
        else:
            rows.append((k, _fmt(v, 4)))
    return _emit(args, res, rows, f"{cfg.name}: disturbance bound (eqs. (54)-(56))", files)


def cmd_check(args) -> int:
    from .report import run_check

    cfg = _load(args)
    if args.phi is None or args.theta is None:
        raise TiltsilError("check needs --phi DEG and --theta DEG")
    phi = _number("--phi", args.phi, -90.0, 90.0)
    theta = _number("--theta", args.theta, -90.0, 90.0)
    res = run_check(cfg, phi, theta, vertices=args.vertices, method=args.method)
    rows = [(k, _fmt(v, 4) if not isinstance(v, list) else ", ".join(_fmt(x, 3) for x in v)) for k, v in res.items()]
    if res["binds"] == "tilt":
        rows.append(("note", "the tilt limits alone cannot produce this wrench (chi = inf)"))
    verdict = "FEASIBLE" if res["feasible"] else "INFEASIBLE"
    return _emit(args, res, rows, f"{cfg.name}: attitude ({phi:g}°, {theta:g}°) is {verdict}")


def cmd_report(args) -> int:
    from .disturbance import WIND_READINGS
    from .report import build_report

    cfg = _load(args)
    _choice("--wind-reading", args.wind_reading, tuple(WIND_READINGS))
    d = None if args.d is None else _number("--d", args.d, lo=0.0)
    _wind(args, cfg)
    out = args.out or f"envelope-report-{cfg.name}"
    if not args.out:
        from tiltsil.paths import check_out_dir

        check_out_dir(out)
    with _progress(args, "report") as cb:
        res, files = build_report(cfg, out, vertices=args.vertices, method=args.method, d=d,
                                  reading=args.wind_reading, progress=cb)
    rows = [("report", str(files[-1])), ("diagonal limit [deg]", _fmt(res["grid"]["diagonal_limit_deg"])),
            ("SCA theta_max [deg]", _fmt(res["max_attitude"]["theta_max_deg"])),
            ("chi1_max", _fmt(res["min_thrust"]["chi1_max"], 4)),
            ("d_max", _fmt(res["disturbance"]["d_max"], 4)),
            ("angle at d [deg]", _fmt(res["disturbance"]["angle_deg_at_d"], 4))]
    return _emit(args, res, rows, f"{cfg.name}: envelope report", files[:-1])


def register(subparsers) -> None:
    """Add the ``envelope`` command group to the ``tiltsil`` parser."""
    env = subparsers.add_parser("envelope", help="feasible attitude envelope (§III, §V of the paper)",
                                description="Feasible attitude envelope of a tilt-rotor quadrotor.")
    sub = env.add_subparsers(dest="envelope_command", metavar="SUBCOMMAND")
    sub.required = True

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE",
                        help="(required) vehicle TOML: a path, or a shipped config as configs/paper_pil.toml or paper_pil")
    common.add_argument("--out", metavar="DIR", help="write PNG plots and CSV data here")
    common.add_argument("--vertices", default="paper", metavar="paper|tight",
                        help="wrench vertex set: the paper's eq. (22) test, or eq. (17)'s corners (default paper)")
    common.add_argument("--method", default="fast", metavar="fast|cvxpy",
                        help="exact numba solver or the cvxpy/Clarabel reference (default fast)")
    common.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    common.add_argument("--no-plots", action="store_true",
                        help="with --out: write the CSV data but no PNG figures (matplotlib is not imported)")

    def add(name, func, help_):
        p = sub.add_parser(name, parents=[common], help=help_, description=help_)
        p.set_defaults(func=func)
        return p

    add("grid", cmd_grid, "Algorithm 1 on the 1° grid: boundary, largest square, feasible fraction (Fig. 1)")
    add("max-attitude", cmd_max_attitude, "SCA of eqs. (25)-(30) with its history (Fig. 2), checked by bisection")
    add("min-thrust", cmd_min_thrust, "minimum per-rotor thrust-to-weight chi_1, eqs. (51)-(52) (Fig. 3)")
    for name, func, help_ in (
        ("disturbance", cmd_disturbance, "largest disturbance bound D, eqs. (54)-(56) (Figs. 4, 16)"),
        ("report", cmd_report, "every envelope result for one config as report.md with plots"),
    ):
        p = add(name, func, help_)
        p.add_argument("--d", metavar="VALUE", default=None,
                       help="disturbance bound for angle_deg_at_d (default: the D of --wind under --wind-reading)")
        p.add_argument("--wind-reading", default="axis", metavar="axis|paper|printed",
                       help="reading of eq. (56): axis = 1/2 rho A Cd v^2 (default), paper = sqrt(3)/2 (the "
                            "paper's 0.034), printed = 3/2")
        p.add_argument("--wind", default="1.0", metavar="M_S", help="wind speed for the default --d (1 m/s)")
    p = add("check", cmd_check, "one attitude: feasible or not, margin, binding wrench vertex and rotor")
    p.add_argument("--phi", metavar="DEG", help="(required) roll [deg], -90..90")
    p.add_argument("--theta", metavar="DEG", help="(required) pitch [deg], -90..90")
