"""What the autopilot at the other end can fly, discovered (``TS_FULL_POSE``), and the refusals
of ``tiltsil mission run`` before anything flies: outside the envelope (:func:`envelope_refusal`) or
attitude steps for an autopilot without full pose (:meth:`Capabilities.refusal`).
"""

from __future__ import annotations

from dataclasses import dataclass


from tiltsil.errors import TiltsilError

from .precheck import PreflightResult
from .schema import AttitudeRamp, AttitudeStep


FULL_POSE_PARAM = "TS_FULL_POSE"


class MissionRefused(TiltsilError):
    """The mission is not flown (envelope, capabilities, arming); the message says why."""


# ---------------------------------------------------------------------------- pre-flight
def envelope_refusal(pre: PreflightResult) -> str | None:
    """None when every commanded attitude is inside the envelope (also with the design wind),
    else the refusal text with a table of the offending steps and their margins."""
    bad = [c for c in pre.checks if c.margin < 0 or c.margin_wind < 0]
    if not bad:
        return None
    rows = [f"{'step':<10}{'kind':<15}{'roll':>7}{'pitch':>7}{'chi':>9}{'limit':>8}{'margin':>9}{'in wind':>9}"]
    for c in bad:
        rows.append(f"{'steps[' + str(c.step_index) + ']':<10}{c.kind:<15}{c.phi_deg:>7.1f}{c.theta_deg:>7.1f}{c.chi:>9.4f}"
                    f"{c.limit:>8.3f}{c.margin:>+9.4f}{c.margin_wind:>+9.4f}")
    return (f"mission leaves the feasibility envelope of {pre.vehicle} (F_max/(m g) = {pre.limit:.3g}, "
            f"design wind {pre.wind_speed_m_s:.2f} m/s); refused (--allow-infeasible flies it anyway):\n  " + "\n  ".join(rows))


def attitude_steps(mission) -> list[tuple[int, str]]:
    return [(i, s.kind) for i, s in enumerate(mission.steps) if isinstance(s, (AttitudeStep, AttitudeRamp))]


@dataclass
class Capabilities:
    full_pose: bool
    source: str  # how it was found out
    autopilot_version: str
    tiltsil: bool = False  # the autopilot is tiltsil autopilot (it has the TS_FULL_POSE parameter)
    #: PX4's output functions as read from its parameters ({output n: function}; None: not read)
    output_functions: dict | None = None
    output_functions_source: str = "airframe (not read)"

    def refusal(self, mission, via: str = "offboard") -> str | None:
        att = attitude_steps(mission)
        if not att:
            return None
        i, kind = att[0]
        if via == "mission":
            return (f"steps[{i}] ({kind}): a MAVLink mission (--via mission) carries no attitude; "
                    "fly attitude steps with offboard setpoints (the default)")
        if self.full_pose:
            return None
        return (f"steps[{i}] ({kind}) commands an attitude, but the autopilot ({self.autopilot_version}) cannot hold "
                f"attitude and position independently ({self.source}): stock PX4's tilt-rotor allocation uses the tilts "
                "for yaw only. Fly waypoint-only missions on it, or use tiltsil autopilot")


async def discover(link, full_pose: str = "auto") -> Capabilities:
    """Full pose from ``TS_FULL_POSE`` (or ``full_pose`` "yes"/"no" stated by the user); its
    presence also says the autopilot is tiltsil autopilot."""
    version = await link.version_string()
    v = await link.param_int(FULL_POSE_PARAM)
    if full_pose in ("yes", "no"):
        caps = Capabilities(full_pose == "yes", f"--full-pose {full_pose}", version, tiltsil=v is not None)
        return caps if caps.tiltsil else await with_output_functions(link, caps)  # a PX4 fork: its own outputs
    if v is not None:
        return Capabilities(v == 1, f"{FULL_POSE_PARAM} = {v}", version, tiltsil=True)
    caps = Capabilities(False, f"no {FULL_POSE_PARAM} parameter", version)
    return await with_output_functions(link, caps)


async def with_output_functions(link, caps: Capabilities) -> Capabilities:
    """``caps`` with the output functions read from the autopilot's parameters (PX4 and forks:
    SERVO_OUTPUT_RAW is mapped by them, :class:`missions.actuator_decode.ActuatorMap`)."""
    from dataclasses import replace

    from .actuator_decode import read_output_functions

    got = await read_output_functions(link)
    if got is None:
        return caps
    prefix, funcs = got
    return replace(caps, output_functions=funcs, output_functions_source=f"{prefix}1..{max(funcs)} read from the autopilot")
