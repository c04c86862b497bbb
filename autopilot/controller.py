"""The paper's two-loop full-pose controller (§IV, Table II), shared by in-process flights
(``tiltsil fly``) and the MAVLink autopilot process.

Structure (the paper's, after its ref. [43]):

* Attitude, outer loop: P on the quaternion error plus the reference's body rates,
  ``Omega_sp = Kp2 * quat_error_vector(q, q_d) + Omega_ff`` (body frame, rad/s), clamped
  component-wise to ``airframe.max_body_rate_rad_s`` (Table I's "maximum angular velocity",
  2 rad/s). ``Omega_ff = PoseSetpoint.omega_frd`` (zero if None); the mission executor supplies
  it during eq. (57) ramps (``missions.executor``), so a ramp is tracked without the lag of the
  ~1 rad/s attitude loop. The angular-acceleration feed-forward comes with it: the D term acts
  on ``dOmega_sp/dt`` (below), which contains ``dOmega_ff/dt``.
* Attitude, inner loop: PID on the body-rate error plus a first-order disturbance observer
  (time constant ``tau_d``), plus compensation of the rigid-body gyroscopic term of eq. (3)::

      M_B = Kp e + Ki int(e) - Kd dOmega/dt - (J Omega) x Omega - d_m_hat,   e = Omega_sp - Omega

* Position, outer loop: P on the position error, ``v_sp = Kp2_pos (p_d - p) + v_ff`` (limits
  below).
* Position, inner loop: PID on the velocity error plus a first-order disturbance observer::

      a_cmd = Kp e_v + Ki int(e_v) - Kd dv/dt - d_f_hat / m + a_ff,      e_v = v_sp - v
      F_B  = m R^T (a_cmd - g e_z)        (NED: gravity is +g e_z, so this compensates it)

  and the wrench ``[F_B; M_B]`` goes to ``allocator.runtime.Allocator.allocate``.
* Position outer loop as PX4's ``_positionControl``: ``v_sp = v_ff + Kp2_pos (p_d - p)``,
  horizontally limited to ``MPC_XY_VEL_MAX`` (and Table I's maximum speed) keeping the P part
  first and scaling the feed-forward into the remaining speed (``constrainXY``), vertically
  clamped to ``[-MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN]`` (:func:`_velocity_setpoint`). AUTO
  trajectories (``autopilot.setpoint_shaping``) add an acceleration feed-forward ``a_ff``
  (``PoseSetpoint.accel_ned``) to ``a_cmd``; offboard setpoints carry none.
* Limit of the manoeuvring force (``controller.force_limit`` of the vehicle config, or
  ``ControllerLimits.force_limit``; docs/flying.md has the figures that chose the default):

  - ``"px4"`` (default): PX4's thrust saturation in the *world* frame on the force demand
    ``F = m (a_cmd - g e_z)`` (:func:`_px4_thrust_limit`): at least ``MPC_THR_MIN`` upward;
    the vertical part first, limited so that a horizontal margin ``MPC_THR_XY_MARG`` stays;
    then the horizontal part scaled along its own direction into what is left of
    ``MPC_THR_MAX``. Thrusts are fractions of the collective thrust 4 F_max (PX4's normalised
    1.0 = every rotor at F_max). The direction of the horizontal force is kept, so a held
    attitude cannot turn a horizontal demand into a vertical one. While it limits, the velocity
    integrator is frozen (PX4 instead winds the horizontal error back, ``MPC_XY_VEL_P_ACC``
    tracking anti-windup; with conditional integration the integrator cannot wind up either).
  - ``"envelope_box"``: eq. (14)'s box as a clip, per *body* axis: the manoeuvring part
    ``dF_B = m R^T a_cmd`` to ``|dF_Bj| <= eps`` and the moment demand to ``|M_Bj| <= gamma``
    (``cfg.envelope``). Whenever the attitude is inside the envelope every demanded wrench is
    producible (eq. (14)'s guarantee) and the allocator never saturates; but clipping each
    body axis on its own bends the force's direction at a tilted attitude, and the vertical
    component that appears moves the altitude during a held-attitude move (metres at 61 deg).
  - ``"none"``: the demand goes to the allocator as computed.

Interpretation of Table II (the paper gives bare numbers; these are tiltsil's readings, also in
``tiltsil.config.Controller``):

* ``rate_kp`` [N m per rad/s], ``rate_ki`` [N m per rad], ``rate_kd`` [N m per rad/s^2]: the
  rate PID outputs a body torque directly (not normalised to [-1, 1] as PX4's rate gains are, and
  not multiplied by J).
* ``attitude_kp`` [1/s]: rad/s of rate setpoint per rad of rotation-vector error.
* ``position_kp`` [1/s]: m/s of velocity setpoint per m of error.
* ``velocity_kp`` [1/s], ``velocity_ki`` [1/s^2], ``velocity_kd`` [-]: the velocity PID outputs an
  acceleration [m/s^2]; the force is then ``m`` times it (so the gains are "scaled by mass").
* ``observer_tau_s``: tau_d, the time constant of both disturbance observers (Table II: 1 s).

Choices that are not in the paper (documented, not tuned to match any figure):

* The PIDs act on the error (``e = Omega_sp - Omega``, ``e_v = v_sp - v``), D included. Table
  II's rate Kd is large next to the inertia (0.2 N m s^2/rad for J_xx = 0.025 kg m^2, Kd/J =
  8 s): differentiating the gyro then makes the discrete loop ``Omega_k+1 ~ Omega_k - (Kd/J)
  (Omega_k - Omega_k-1)`` unstable on a lag-free rigid body (seen in development, also with a
  20 Hz derivative filter); with the simulator's motor (20 ms) and servo (30 ms) lags it is
  stable. So that stability does not hinge on actuator lag, the default
  ``derivative="model"`` takes ``dOmega/dt`` from the model, ``J dOmega/dt = m_pid`` (the
  observer and the gyroscopic compensation cancel the rest), and solves the PID for its
  output::

      m_pid = J/(J+Kd) (Kp e + Ki int(e) + Kd dOmega_sp/dt)

  (``dOmega_sp/dt`` by a filtered finite difference of the rate setpoint, which is one
  integration smoother than the gyro). This is the continuous-time PID exactly; per axis the
  attitude loop then has the characteristic polynomial
  ``(J+Kd) s^3 + (Kp + Kd Kp2) s^2 + (Kp Kp2 + Ki) s + Ki Kp2``: for roll with Table II's
  gains, poles at -0.90 and -0.44 +- 0.89j rad/s (a ~1 rad/s attitude loop, zeta ~ 0.44).
  On the simulator both realisations agree within a fraction of a degree
  (tests/test_controller.py).
  The velocity loop likewise: ``a_pid = (Kp e_v + Ki int(e_v) + Kd dv_sp/dt) / (1 + Kd)``.
  ``derivative="measured"`` differentiates the measurements instead (through a first-order
  low-pass at ``derivative_cutoff_hz``; only for gains with Kd/J << 1).
* Anti-windup: integrators freeze while the allocator reports saturation (conditional
  integration) -- the velocity integrator also while the force limit (PX4's or the envelope
  box) limits, the rate integrator of axis j while ``M_Bj`` is clipped by the box; both observers are
  driven by the wrench actually achieved (below), which is the clipped one, so neither
  saturation nor the clip is mistaken for a disturbance. The integrators are also clamped to
  ``integrator_limit`` (N m for the rate loop, m/s^2 for the velocity loop).
* Saturation priority: the allocator is asked to keep ``[m R^T (-g e_z); M_B]`` (gravity
  compensation and the moment) and to scale the rest (the manoeuvring force) when the wrench
  is infeasible -- attitude and altitude before lateral motion (``allocator.runtime``).
* The observers are driven by the wrench the allocator actually *achieved* (``achieved_wrench``),
  not the one requested, so saturation is not mistaken for a disturbance.
* While ``estimate.on_ground`` is true and the setpoint is below the ground-contact altitude
  the integrators and observers are held at zero (no windup on the ground before take-off).

The observer (for the rotation; the translation is the same with m, v and the world frame):
``J dOmega/dt = M + (J Omega) x Omega + d``; with ``z = d_hat - J Omega / tau``,
``dz/dt = -(M + (J Omega) x Omega + d_hat) / tau`` gives ``d(d_hat)/dt = (d - d_hat) / tau``
without differentiating the gyro.

``update(time_us, estimate, setpoint)`` is deterministic: the only state is in this object, time
is integer microseconds, and ``dt`` is taken from successive ``time_us`` (the first call uses
``1 / controller.rate_hz``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numba import njit

from tiltsil.records import fast_instance
from tiltsil.allocator import runtime as _runtime
from tiltsil.allocator.minmax import OUT_ACHIEVED, allocate_into
from tiltsil.config import VehicleConfig
from tiltsil.frames import dcm_elements, quat_angle, quat_to_dcm
from tiltsil.setpoint import PoseSetpoint  # noqa: F401  (defined in the core; re-exported here)

__all__ = ["PoseSetpoint", "ControlOutput", "FullPoseController", "ControllerLimits"]


@dataclass
class ControlOutput:
    time_us: int
    wrench_frd: np.ndarray  # (6,) requested [F_B; M_B], N and N m
    allocation: Any  # allocator.runtime.Allocation
    motor_speed_rad_s: np.ndarray  # (4,)
    tilt_rad: np.ndarray  # (4,)
    rate_setpoint_frd: np.ndarray  # (3,) rad/s
    velocity_setpoint_ned: np.ndarray  # (3,) m/s
    accel_command_ned: np.ndarray  # (3,) m/s^2 (without gravity)
    force_disturbance_ned: np.ndarray  # (3,) N, observer estimate
    moment_disturbance_frd: np.ndarray  # (3,) N m, observer estimate
    attitude_error_rad: float  # angle between q and q_d


@dataclass(frozen=True)
class ControllerLimits:
    """Limits that are not in Table II (see module docstring). ``None`` -> vehicle config."""

    velocity_limit_m_s: float | None = None  # horizontal; default min(MPC_XY_VEL_MAX, cfg.airframe.max_speed_m_s)
    body_rate_limit_rad_s: float | None = None  # default cfg.airframe.max_body_rate_rad_s
    derivative: str = "model"  # "model" or "measured" (see module docstring)
    derivative_cutoff_hz: float = 20.0
    rate_integrator_limit_nm: float = 1.0
    velocity_integrator_limit_m_s2: float = 3.0
    # the manoeuvring-force limiter (tiltsil.config.FORCE_LIMITS); None: cfg.controller.force_limit
    force_limit: str | None = None


class _AllocatorLike(Protocol):
    def allocate(self, wrench_frd: np.ndarray) -> Any: ...


# ---------------------------------------------------------------------------------------------
# Compiled kernels (pure functions of arrays; the object below keeps the state)
# ---------------------------------------------------------------------------------------------

# state vector s (N_STATE,): offsets of its 3-vectors
S_RATE_I = 0  # rate integrator [N m]
S_VEL_I = 3  # velocity integrator [m/s^2]
S_ZM = 6  # rotation observer z [N m]
S_ZF = 9  # translation observer z [N]
S_DOMEGA = 12  # filtered dOmega/dt [rad/s^2] (derivative="measured")
S_DV = 15  # filtered dv/dt [m/s^2] (derivative="measured")
S_OMEGA_PREV = 18  # previous Omega [rad/s]
S_V_PREV = 21  # previous v [m/s]
S_DM = 24  # d_m_hat [N m, body]
S_DF = 27  # d_f_hat [N, world]
S_RATE_SP_PREV = 30  # previous rate setpoint [rad/s]
S_DRATE_SP = 33  # filtered d(rate_sp)/dt [rad/s^2]
S_VSP_PREV = 36  # previous velocity setpoint [m/s]
S_DVSP = 39  # filtered d(v_sp)/dt [m/s^2]
N_STATE = 42

# parameter vector p (N_PARAM,): 3-vector blocks (P_*), then scalars (K_*)
P_RATE_KP, P_RATE_KI, P_RATE_KD = 0, 3, 6  # rate PID [N m per rad/s, per rad, per rad/s^2]
P_ATT_KP = 9  # attitude P [1/s]
P_VEL_KP, P_VEL_KI, P_VEL_KD = 12, 15, 18  # velocity PID [1/s, 1/s^2, -]
P_POS_KP = 21  # position P [1/s]
P_J = 24  # principal inertias [kg m^2]
K_MASS = 27  # [kg]
K_G = 28  # [m/s^2]
K_TAU = 29  # observer time constant tau_d [s]
K_VMAX = 30  # velocity setpoint limit [m/s]
K_RATEMAX = 31  # body-rate setpoint limit [rad/s]
K_LPF_HZ = 32  # derivative low-pass cutoff [Hz]
K_I_RATE_LIM = 33  # rate integrator clamp [N m]
K_I_VEL_LIM = 34  # velocity integrator clamp [m/s^2]
K_MEASURED = 35  # derivative mode: 0 "model", 1 "measured"
K_BOX = 36  # force limit: FL_NONE, FL_BOX (eq. (14) envelope box), FL_PX4
K_EPS = 37  # eq. (14) force margin eps [N]
K_GAMMA = 38  # eq. (14) moment margin gamma [N m]
K_VUP = 39  # climb velocity-setpoint limit [m/s] (MPC_Z_VEL_MAX_UP)
K_VDN = 40  # descent velocity-setpoint limit [m/s] (MPC_Z_VEL_MAX_DN)
K_TMAX = 41  # largest collective thrust [N] (MPC_THR_MAX * 4 F_max)
K_TMIN = 42  # smallest upward thrust [N] (MPC_THR_MIN * 4 F_max)
K_XYMARG = 43  # horizontal thrust margin [N] (MPC_THR_XY_MARG * 4 F_max)
N_PARAM = 44
#: force-limit codes (K_BOX), by config name (tiltsil.config.FORCE_LIMITS)
FL_NONE, FL_BOX, FL_PX4 = 0, 1, 2
FORCE_LIMIT_CODES = {"none": FL_NONE, "envelope_box": FL_BOX, "px4": FL_PX4}


@njit(cache=True)
def _velocity_setpoint_xyz(p, pos, pos_sp, vel_ff):
    """PX4's ``_positionControl``: ``v_sp = v_ff + Kp (p_sp - p)``; horizontally limited to
    ``K_VMAX`` keeping the P part first and scaling the feed-forward into the remaining speed
    (``ControlMath::constrainXY``), vertically clamped to [-``K_VUP``, ``K_VDN``] (NED).
    Returns the three components (no array: the compiled step calls it every tick)."""
    vp0 = p[P_POS_KP] * (pos_sp[0] - pos[0])
    vp1 = p[P_POS_KP + 1] * (pos_sp[1] - pos[1])
    vp2 = p[P_POS_KP + 2] * (pos_sp[2] - pos[2])
    vmax = p[K_VMAX]
    vx = vp0 + vel_ff[0]
    vy = vp1 + vel_ff[1]
    if vx * vx + vy * vy > vmax * vmax:
        n0 = math.sqrt(vp0 * vp0 + vp1 * vp1)
        if n0 >= vmax:  # the P part alone is too fast: it, scaled to the limit
            vx = vp0 / n0 * vmax
            vy = vp1 / n0 * vmax
        else:  # the largest s in [0, 1] with |v_p + s v_ff| = vmax
            a = vel_ff[0] * vel_ff[0] + vel_ff[1] * vel_ff[1]
            b = 2.0 * (vp0 * vel_ff[0] + vp1 * vel_ff[1])
            c = n0 * n0 - vmax * vmax
            sc = (-b + math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
            vx = vp0 + sc * vel_ff[0]
            vy = vp1 + sc * vel_ff[1]
    return vx, vy, min(p[K_VDN], max(-p[K_VUP], vp2 + vel_ff[2]))


@njit(cache=True)
def _velocity_setpoint(p, pos, pos_sp, vel_ff):
    """:func:`_velocity_setpoint_xyz` as a (3,) array."""
    out = np.empty(3)
    out[0], out[1], out[2] = _velocity_setpoint_xyz(p, pos, pos_sp, vel_ff)
    return out


@njit(cache=True)
def _px4_thrust_limit_xyz(f0, f1, f2, t_max, t_min, xy_margin):
    """PX4's thrust saturation (``PositionControl::_velocityControl`` with the thrust floor of
    ``_accelerationControl``) applied to the world-frame force demand ``f`` [N, NED; hover is
    (0, 0, -m g)]: the upward force at least ``t_min``; the vertical part limited to
    ``sqrt(t_max^2 - min(|f_xy|, xy_margin)^2)`` (vertical first, a horizontal margin kept);
    then the horizontal part scaled *along its own direction* to ``sqrt(t_max^2 - f_z^2)``.
    Returns (f0, f1, f2, limited)."""
    limited = False
    if f2 > -t_min:
        f2 = -t_min
        limited = True
    nxy = math.sqrt(f0 * f0 + f1 * f1)
    held = min(nxy, xy_margin)
    fz_max = math.sqrt(max(t_max * t_max - held * held, 0.0))
    if f2 < -fz_max:
        f2 = -fz_max
        limited = True
    rem = t_max * t_max - f2 * f2
    fxy_max = math.sqrt(rem) if rem > 0.0 else 0.0
    if nxy > fxy_max:
        sc = fxy_max / nxy
        f0 *= sc
        f1 *= sc
        limited = True
    return f0, f1, f2, limited


@njit(cache=True)
def _px4_thrust_limit(f, t_max, t_min, xy_margin):
    """:func:`_px4_thrust_limit_xyz` on the (3,) array ``f``, in place; returns True if anything
    was limited."""
    f[0], f[1], f[2], limited = _px4_thrust_limit_xyz(f[0], f[1], f[2], t_max, t_min, xy_margin)
    return limited


# output vector of _control_step: the allocator's block (allocator.minmax.OUT_*, OUT_N = 30)
# first, then these 3-/6-vectors
O_WRENCH, O_RATE_SP, O_VEL_SP, O_ACMD, O_DF, O_DM = 30, 36, 39, 42, 45, 48
N_OUT = 51


@njit(cache=True, inline="always")
def _clip_gamma(v, gam):
    """(v clipped to [-gam, gam], 1.0 if it was clipped else 0.0)."""
    if v > gam:
        return gam, 1.0
    if v < -gam:
        return -gam, 1.0
    return v, 0.0


@njit(cache=True)
def _control_law_into(p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first, acc_ff, R, out):
    """:func:`_control_law` writing into ``out`` (the ``O_*`` layout of :func:`_control_step`:
    wrench at ``O_WRENCH``, rate setpoint, velocity setpoint, a_cmd) with ``R`` = R(q) given;
    returns (e_att (3 scalars), clip (4 scalars)). No temporaries except in the envelope-box
    limiter (the same arithmetic as the array form, term by term)."""
    J0 = p[P_J]
    J1 = p[P_J + 1]
    J2 = p[P_J + 2]
    m = p[K_MASS]
    g = p[K_G]
    measured = p[K_MEASURED] > 0.5
    # ---- attitude outer loop ---- (tiltsil.frames.quat_error_vector: q^* (x) q_sp)
    a0 = q[0]
    a1 = -q[1]
    a2 = -q[2]
    a3 = -q[3]
    b0 = q_sp[0]
    b1 = q_sp[1]
    b2 = q_sp[2]
    b3 = q_sp[3]
    qe0 = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
    qe1 = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
    qe2 = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
    qe3 = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0
    sg = 2.0 if qe0 >= 0.0 else -2.0
    e0 = sg * qe1
    e1 = sg * qe2
    e2 = sg * qe3
    rmax = p[K_RATEMAX]
    out[O_RATE_SP] = min(rmax, max(-rmax, p[P_ATT_KP] * e0 + omega_ff[0]))
    out[O_RATE_SP + 1] = min(rmax, max(-rmax, p[P_ATT_KP + 1] * e1 + omega_ff[1]))
    out[O_RATE_SP + 2] = min(rmax, max(-rmax, p[P_ATT_KP + 2] * e2 + omega_ff[2]))
    # ---- position outer loop ----
    out[O_VEL_SP], out[O_VEL_SP + 1], out[O_VEL_SP + 2] = _velocity_setpoint_xyz(p, pos, pos_sp, vel_ff)
    if first:
        for i in range(3):
            s[S_OMEGA_PREV + i] = omega[i]
            s[S_V_PREV + i] = vel[i]
            s[S_RATE_SP_PREV + i] = out[O_RATE_SP + i]
            s[S_VSP_PREV + i] = out[O_VEL_SP + i]
    # ---- derivatives (first-order low-pass of finite differences) ----
    a_lpf = dt / (dt + 1.0 / (2.0 * math.pi * p[K_LPF_HZ]))
    for i in range(3):
        r_sp = out[O_RATE_SP + i]
        v_sp = out[O_VEL_SP + i]
        s[S_DOMEGA + i] += a_lpf * ((omega[i] - s[S_OMEGA_PREV + i]) / dt - s[S_DOMEGA + i])
        s[S_DV + i] += a_lpf * ((vel[i] - s[S_V_PREV + i]) / dt - s[S_DV + i])
        s[S_DRATE_SP + i] += a_lpf * ((r_sp - s[S_RATE_SP_PREV + i]) / dt - s[S_DRATE_SP + i])
        s[S_DVSP + i] += a_lpf * ((v_sp - s[S_VSP_PREV + i]) / dt - s[S_DVSP + i])
        s[S_OMEGA_PREV + i] = omega[i]
        s[S_V_PREV + i] = vel[i]
        s[S_RATE_SP_PREV + i] = r_sp
        s[S_VSP_PREV + i] = v_sp
    # ---- rate inner loop: PID on e = Omega_sp - Omega ----
    w0 = omega[0]
    w1 = omega[1]
    w2 = omega[2]
    jw0 = J0 * w0
    jw1 = J1 * w1
    jw2 = J2 * w2
    for i in range(3):
        if i == 0:
            gy = jw1 * w2 - jw2 * w1
            Ji = J0
        elif i == 1:
            gy = jw2 * w0 - jw0 * w2
            Ji = J1
        else:
            gy = jw0 * w1 - jw1 * w0
            Ji = J2
        e = out[O_RATE_SP + i] - omega[i]
        kd = p[P_RATE_KD + i]
        kp = p[P_RATE_KP + i]
        if measured:  # de/dt from the differentiated (filtered) measurement
            m_pid = kp * e + s[S_RATE_I + i] + kd * (s[S_DRATE_SP + i] - s[S_DOMEGA + i])
        else:  # de/dt = dOmega_sp/dt - m_pid / J  (model), solved for m_pid
            m_pid = (kp * e + s[S_RATE_I + i] + kd * s[S_DRATE_SP + i]) * Ji / (Ji + kd)
        out[O_WRENCH + 3 + i] = m_pid - gy - s[S_DM + i]
    box = p[K_BOX] == FL_BOX
    c0 = c1 = c2 = c3 = 0.0
    if box:  # eq. (14): |M_Bj| <= gamma
        gam = p[K_GAMMA]
        out[O_WRENCH + 3], c1 = _clip_gamma(out[O_WRENCH + 3], gam)
        out[O_WRENCH + 4], c2 = _clip_gamma(out[O_WRENCH + 4], gam)
        out[O_WRENCH + 5], c3 = _clip_gamma(out[O_WRENCH + 5], gam)
    # ---- velocity inner loop: PID on e_v = v_sp - v ----
    for i in range(3):
        e = out[O_VEL_SP + i] - vel[i]
        kd = p[P_VEL_KD + i]
        kp = p[P_VEL_KP + i]
        if measured:
            a_pid = kp * e + s[S_VEL_I + i] + kd * (s[S_DVSP + i] - s[S_DV + i])
        else:  # de_v/dt = dv_sp/dt - a_pid
            a_pid = (kp * e + s[S_VEL_I + i] + kd * s[S_DVSP + i]) / (1.0 + kd)
        out[O_ACMD + i] = a_pid - s[S_DF + i] / m + acc_ff[i]
    if box:  # eq. (14): |F_Bj + W_Bj| <= eps, i.e. the manoeuvring part m R^T a_cmd clipped
        a_cmd = out[O_ACMD:O_ACMD + 3].copy()
        eps = p[K_EPS]
        dfb = R.T @ (m * a_cmd)
        clipped = False
        for i in range(3):
            if dfb[i] > eps:
                dfb[i] = eps
                clipped = True
            elif dfb[i] < -eps:
                dfb[i] = -eps
                clipped = True
        if clipped:
            c0 = 1.0
            a_cmd = (R @ dfb) / m
        for i in range(3):  # gravity compensation m R^T (-g e_z) = -m g R[2, :]
            out[O_WRENCH + i] = dfb[i] - m * g * R[2, i]
            out[O_ACMD + i] = a_cmd[i]
    else:
        fw0 = m * out[O_ACMD]
        fw1 = m * out[O_ACMD + 1]
        fw2 = m * (out[O_ACMD + 2] - g)
        if p[K_BOX] == FL_PX4:
            fw0, fw1, fw2, lim = _px4_thrust_limit_xyz(fw0, fw1, fw2, p[K_TMAX], p[K_TMIN], p[K_XYMARG])
            if lim:
                c0 = 1.0
                out[O_ACMD] = fw0 / m
                out[O_ACMD + 1] = fw1 / m
                out[O_ACMD + 2] = fw2 / m + g
        # R^T f_world (the BLAS product R.T @ f of the array form: the same sums from 0.0)
        for i in range(3):
            out[O_WRENCH + i] = 0.0 + R[0, i] * fw0 + R[1, i] * fw1 + R[2, i] * fw2
    return e0, e1, e2, c0, c1, c2, c3


@njit(cache=True)
def _control_law(p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first, acc_ff):
    """One control step. Returns (wrench(6), rate_sp(3), vel_sp(3), a_cmd(3), e_att(3),
    clip(4)): ``clip[0]`` 1 if the manoeuvring force was limited (envelope box or PX4
    limiter), ``clip[1:4]`` 1 per clipped moment axis (envelope box); ``a_cmd`` is the
    (limited) commanded acceleration. ``acc_ff`` [m/s^2, NED] is the trajectory's acceleration
    feed-forward (PX4's ``a_ff``; zero for offboard setpoints). Updates the derivative filters
    in ``s`` (integrators/observers: :func:`_post_update`). (:func:`_control_law_into` with
    arrays.)"""
    o = np.empty(N_OUT)
    e0, e1, e2, c0, c1, c2, c3 = _control_law_into(p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first, acc_ff,
                                                   quat_to_dcm(q), o)
    e_att = np.array([e0, e1, e2])
    clip = np.array([c0, c1, c2, c3])
    return (o[O_WRENCH:O_WRENCH + 6].copy(), o[O_RATE_SP:O_RATE_SP + 3].copy(), o[O_VEL_SP:O_VEL_SP + 3].copy(),
            o[O_ACMD:O_ACMD + 3].copy(), e_att, clip)


@njit(cache=True)
def _post_update_core(p, s, dt, vel, q, omega, rate_sp, vel_sp, achieved, saturated, hold, c0, c1, c2, c3, R, f_world):
    """:func:`_post_update` with the clip flags as scalars, ``R`` = R(q) given and ``f_world``
    (3,) the buffer of R f_achieved (``np.dot`` into it: the BLAS product of ``R @ f``)."""
    m = p[K_MASS]
    g = p[K_G]
    tau = p[K_TAU]
    if hold:
        for i in range(3):
            s[S_RATE_I + i] = 0.0
            s[S_VEL_I + i] = 0.0
            s[S_DM + i] = 0.0
            s[S_DF + i] = 0.0
            s[S_ZM + i] = -p[P_J + i] * omega[i] / tau
            s[S_ZF + i] = -m * vel[i] / tau
        return
    w0 = omega[0]
    w1 = omega[1]
    w2 = omega[2]
    jw0 = p[P_J] * w0
    jw1 = p[P_J + 1] * w1
    jw2 = p[P_J + 2] * w2
    np.dot(R, achieved[0:3], f_world)
    for i in range(3):
        if i == 0:
            gy = jw1 * w2 - jw2 * w1
            ci = c1
        elif i == 1:
            gy = jw2 * w0 - jw0 * w2
            ci = c2
        else:
            gy = jw0 * w1 - jw1 * w0
            ci = c3
        # rotation observer: dz = -(M + gyro + d_hat)/tau ; d_hat = z + J omega / tau
        s[S_ZM + i] += -dt * (achieved[3 + i] + gy + s[S_DM + i]) / tau
        s[S_DM + i] = s[S_ZM + i] + p[P_J + i] * omega[i] / tau
        # translation observer (world frame): m dv/dt = F_world + m g e_z + d
        gz = m * g if i == 2 else 0.0
        s[S_ZF + i] += -dt * (f_world[i] + gz + s[S_DF + i]) / tau
        s[S_DF + i] = s[S_ZF + i] + m * vel[i] / tau
        if not saturated:
            if ci < 0.5:
                li = p[K_I_RATE_LIM]
                s[S_RATE_I + i] = min(li, max(-li, s[S_RATE_I + i] + p[P_RATE_KI + i] * (rate_sp[i] - omega[i]) * dt))
            if c0 < 0.5:
                lv = p[K_I_VEL_LIM]
                s[S_VEL_I + i] = min(lv, max(-lv, s[S_VEL_I + i] + p[P_VEL_KI + i] * (vel_sp[i] - vel[i]) * dt))


@njit(cache=True)
def _post_update(p, s, dt, vel, q, omega, rate_sp, vel_sp, achieved, saturated, hold, clip):
    """Integrators and observers, driven by the achieved wrench (see module docstring);
    ``clip`` from :func:`_control_law` conditions the integrators like saturation does."""
    _post_update_core(p, s, dt, vel, q, omega, rate_sp, vel_sp, achieved, saturated, hold, clip[0], clip[1], clip[2], clip[3],
                      quat_to_dcm(q), np.empty(3))





# the allocation-policy selection point: the runtime's (``clip`` and ``prioritized``) where it
# has several policies, else the one prioritized allocator (policy code 0)
if hasattr(_runtime, "allocate_policy_into"):
    _allocate_policy_into = _runtime.allocate_policy_into
    _POLICY_CODES = {name: i for i, name in enumerate(_runtime.POLICIES)}
else:

    @njit(cache=True)
    def _allocate_policy_into(policy, out, wrench, keep, has_keep, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz, kf):
        return allocate_into(out, wrench, keep, has_keep, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz, kf)

    _POLICY_CODES = {"prioritized": 0}


@njit(cache=True)
def _control_step(out, p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first, hold, acc_ff, policy,
                  m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz, kf):
    """One whole control step with the default allocator, in one compiled call: exactly
    :func:`_control_law`, the ``keep`` wrench, :func:`allocator.minmax.allocate_into` and
    :func:`_post_update` as :meth:`FullPoseController.update` calls them one by one (the same
    arithmetic, on ``out`` instead of temporaries: :func:`_control_law_into`).
    Writes ``out`` (see the ``O_*`` offsets); returns (mode, demand, scale, attitude angle);
    mode -1: the wrench was not finite (integrators and observers not updated)."""
    work = np.empty(18)  # R(q), the keep wrench and R f_achieved: one allocation per step
    R = work[0:9].reshape((3, 3))
    keep = work[9:15]
    f_world = work[15:18]
    e = dcm_elements(q[0], q[1], q[2], q[3])  # tiltsil.frames.quat_to_dcm
    R[0, 0], R[0, 1], R[0, 2] = e[0], e[1], e[2]
    R[1, 0], R[1, 1], R[1, 2] = e[3], e[4], e[5]
    R[2, 0], R[2, 1], R[2, 2] = e[6], e[7], e[8]
    _, _, _, c0, c1, c2, c3 = _control_law_into(p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first, acc_ff, R, out)
    wrench = out[O_WRENCH:O_WRENCH + 6]
    c = -p[K_MASS] * p[K_G]
    for i in range(3):
        keep[i] = c * R[2, i]
        keep[3 + i] = wrench[3 + i]
    mode, demand, scale = _allocate_policy_into(policy, out, wrench, keep, True, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights,
                                                lipschitz, kf)
    if mode < 0:
        return mode, demand, scale, 0.0
    _post_update_core(p, s, dt, vel, q, omega, out[O_RATE_SP:O_RATE_SP + 3], out[O_VEL_SP:O_VEL_SP + 3],
                      out[OUT_ACHIEVED:OUT_ACHIEVED + 6], mode >= 2, hold, c0, c1, c2, c3, R, f_world)
    for i in range(3):
        out[O_DF + i] = s[S_DF + i]
        out[O_DM + i] = s[S_DM + i]
    return mode, demand, scale, quat_angle(q, q_sp)


class FullPoseController:
    """The paper's two-loop controller (see the module docstring for the laws and units).

    ``allocator``: anything with ``allocate(wrench_frd)`` returning the
    ``allocator.runtime.Allocation`` fields; by default ``allocator.runtime.allocator_for(cfg)``
    (the config's allocation policy).
    """

    def __init__(self, cfg: VehicleConfig, allocator: _AllocatorLike | None = None, limits: ControllerLimits | None = None):
        self.cfg = cfg
        self.limits = limits or ControllerLimits()
        if allocator is None:  # the config's policy (controller.allocation; default prioritized)
            allocator = _runtime.allocator_for(cfg)
        self.allocator = allocator
        from tiltsil.allocator.runtime import Allocator

        # the runtime's own allocators run inside the controller's compiled step (_control_step),
        # the policy chosen there by its code (allocator.runtime.allocate_policy_into)
        pol = getattr(type(allocator), "policy", "prioritized")
        own = isinstance(allocator, Allocator) and type(allocator).__module__ == _runtime.__name__
        self._policy = _POLICY_CODES.get(pol) if own else None
        self._fused = self._policy is not None
        import inspect

        try:
            self._keep_ok = "keep" in inspect.signature(allocator.allocate).parameters
        except (TypeError, ValueError):
            self._keep_ok = False
        c = cfg.controller
        lim = self.limits
        p = np.zeros(N_PARAM)
        for off, v in ((P_RATE_KP, c.rate_kp), (P_RATE_KI, c.rate_ki), (P_RATE_KD, c.rate_kd), (P_ATT_KP, c.attitude_kp),
                       (P_VEL_KP, c.velocity_kp), (P_VEL_KI, c.velocity_ki), (P_VEL_KD, c.velocity_kd), (P_POS_KP, c.position_kp),
                       (P_J, cfg.airframe.inertia_kg_m2)):
            p[off : off + 3] = v
        p[K_MASS] = cfg.airframe.mass_kg
        p[K_G] = cfg.environment.gravity_m_s2
        p[K_TAU] = c.observer_tau_s
        pc = cfg.position_control
        p[K_VMAX] = lim.velocity_limit_m_s if lim.velocity_limit_m_s is not None else min(pc.MPC_XY_VEL_MAX, cfg.airframe.max_speed_m_s)
        p[K_VUP] = pc.MPC_Z_VEL_MAX_UP
        p[K_VDN] = pc.MPC_Z_VEL_MAX_DN
        collective = 4.0 * cfg.max_thrust_n  # PX4's normalised thrust 1.0: every rotor at F_max
        p[K_TMAX] = pc.MPC_THR_MAX * collective
        p[K_TMIN] = pc.MPC_THR_MIN * collective
        p[K_XYMARG] = pc.MPC_THR_XY_MARG * collective
        p[K_RATEMAX] = lim.body_rate_limit_rad_s if lim.body_rate_limit_rad_s is not None else cfg.airframe.max_body_rate_rad_s
        p[K_LPF_HZ] = lim.derivative_cutoff_hz
        p[K_I_RATE_LIM] = lim.rate_integrator_limit_nm
        p[K_I_VEL_LIM] = lim.velocity_integrator_limit_m_s2
        if lim.derivative not in ("model", "measured"):
            raise ValueError(f"derivative = {lim.derivative!r}: expected 'model' or 'measured'")
        p[K_MEASURED] = 1.0 if lim.derivative == "measured" else 0.0
        fl_name = lim.force_limit if lim.force_limit is not None else c.force_limit
        if fl_name not in FORCE_LIMIT_CODES:
            raise ValueError(f"force_limit = {fl_name!r}: expected one of {', '.join(FORCE_LIMIT_CODES)}")
        self.force_limit = fl_name
        p[K_BOX] = float(FORCE_LIMIT_CODES[fl_name])
        p[K_EPS] = cfg.envelope.force_margin_n
        p[K_GAMMA] = cfg.envelope.moment_margin_nm
        self._p = p
        self._default_dt = 1.0 / c.rate_hz
        self.reset()

    def reset(self) -> None:
        self._s = np.zeros(N_STATE)
        self._last_us: int | None = None
        self._initialised = False

    @property
    def params(self) -> np.ndarray:
        return self._p.copy()

    @property
    def compiled(self) -> bool:
        """True when the allocator runs inside the compiled step (:func:`_control_step`): the
        default ``allocator.runtime.Allocator``. Then :meth:`loop_handle` may be used."""
        return self._fused

    def loop_handle(self) -> tuple:
        """``(p, s, allocator_args)`` for a compiled loop that calls :func:`_control_step` itself
        (``missions.fast_loop``): the parameter vector, the live state vector (mutated in place)
        and the allocator's compiled arguments. The loop reports the last tick's time back with
        :meth:`set_last_time` (the controller's only other state)."""
        if not self._fused:
            raise RuntimeError("loop_handle needs the default compiled allocator")
        return self._p, self._s, (self._policy, *self.allocator.kernel_args)

    @property
    def last_time_us(self) -> int | None:
        return self._last_us

    def set_last_time(self, time_us: int) -> None:
        """Record ``time_us`` as the last control step (after a compiled loop ran ticks)."""
        self._last_us = int(time_us)
        self._initialised = True

    def update(self, time_us: int, estimate: Any, setpoint: PoseSetpoint) -> ControlOutput:
        """One control step. ``estimate`` has ``position_ned``, ``velocity_ned``, ``quat``,
        ``omega_frd`` and optionally ``on_ground`` (e.g. a simulator ``VehicleState``)."""
        if self._last_us is None or time_us <= self._last_us:
            dt = self._default_dt
        else:
            dt = (time_us - self._last_us) * 1e-6
        self._last_us = time_us
        pos = np.asarray(estimate.position_ned, dtype=float)
        vel = np.asarray(estimate.velocity_ned, dtype=float)
        q = np.asarray(estimate.quat, dtype=float)
        om = np.asarray(estimate.omega_frd, dtype=float)
        s = self._s
        first = not self._initialised  # derivative filters start from the current values
        self._initialised = True
        vff = setpoint.velocity_ned if setpoint.velocity_ned is not None else _ZERO3
        wff = setpoint.omega_frd if setpoint.omega_frd is not None else _ZERO3
        aff = getattr(setpoint, "accel_ned", None)
        aff = _ZERO3 if aff is None else np.asarray(aff, float)
        pos_sp = np.asarray(setpoint.position_ned, dtype=float)
        q_sp = np.asarray(setpoint.quat, dtype=float)
        hold = bool(getattr(estimate, "on_ground", False)) and pos_sp[2] > pos[2] - 0.05
        if self._fused:
            return self._update_fused(time_us, dt, s, pos, vel, q, om, pos_sp, q_sp, np.asarray(vff, float), np.asarray(wff, float), first, hold,
                                      aff)
        wrench, rate_sp, vel_sp, a_cmd, e_att, clip = _control_law(
            self._p, s, dt, pos, vel, q, om, pos_sp, q_sp, np.asarray(vff, float), np.asarray(wff, float), first, aff
        )
        if self._keep_ok:  # saturation priority: keep gravity compensation and the moment
            keep = np.empty(6)
            keep[0:3] = -self._p[K_MASS] * self._p[K_G] * quat_to_dcm(q)[2, :]
            keep[3:6] = wrench[3:6]
            alloc = self.allocator.allocate(wrench, keep=keep)
        else:
            alloc = self.allocator.allocate(wrench)
        achieved = np.asarray(getattr(alloc, "achieved_wrench", wrench), dtype=float)
        _post_update(self._p, s, dt, vel, q, om, rate_sp, vel_sp, achieved, bool(alloc.saturated), hold, clip)
        ang = float(quat_angle(q, q_sp))
        return ControlOutput(
            time_us=time_us,
            wrench_frd=wrench,
            allocation=alloc,
            motor_speed_rad_s=np.asarray(alloc.rotor_speed_rad_s, dtype=float),
            tilt_rad=np.asarray(alloc.tilt_rad, dtype=float),
            rate_setpoint_frd=rate_sp,
            velocity_setpoint_ned=vel_sp,
            accel_command_ned=a_cmd,
            force_disturbance_ned=s[S_DF : S_DF + 3].copy(),
            moment_disturbance_frd=s[S_DM : S_DM + 3].copy(),
            attitude_error_rad=ang,
        )


    def _update_fused(self, time_us, dt, s, pos, vel, q, om, pos_sp, q_sp, vff, wff, first, hold, aff) -> ControlOutput:
        """:meth:`update` with the default ``Allocator``: the same computations in one compiled
        call (:func:`_control_step`), the same outputs."""
        al = self.allocator
        out = np.empty(N_OUT)
        mode, demand, scale, ang = _control_step(out, self._p, s, dt, pos, vel, q, om, pos_sp, q_sp, vff, wff, first, hold, aff, self._policy,
                                                 *al.kernel_args)
        wrench = out[O_WRENCH : O_WRENCH + 6]
        if mode < 0:
            raise ValueError(f"wrench must be 6 finite numbers, got {wrench.copy()!r}")
        alloc = _runtime.Allocation.from_outputs(out, wrench, mode, demand, scale)
        speed, tilt = alloc.rotor_speed_rad_s, alloc.tilt_rad
        return fast_instance(
            ControlOutput,
            {
                "time_us": time_us,
                "wrench_frd": wrench,
                "allocation": alloc,
                "motor_speed_rad_s": speed,
                "tilt_rad": tilt,
                "rate_setpoint_frd": out[O_RATE_SP : O_RATE_SP + 3],
                "velocity_setpoint_ned": out[O_VEL_SP : O_VEL_SP + 3],
                "accel_command_ned": out[O_ACMD : O_ACMD + 3],
                "force_disturbance_ned": out[O_DF : O_DF + 3],
                "moment_disturbance_frd": out[O_DM : O_DM + 3],
                "attitude_error_rad": float(ang),
            }
        )


_ZERO3 = np.zeros(3)


def attitude_settling_time_s(cfg: VehicleConfig) -> float:
    """2 % settling time [s] of the attitude loop with the config's gains: 4 / |Re p|_min over
    the roots p of each axis' closed-loop characteristic polynomial (module docstring)

        (J + Kd) s^3 + (Kp + Kd Kp2) s^2 + (Kp Kp2 + Ki) s + Ki Kp2,

    J the axis inertia, Kp/Ki/Kd the rate PID and Kp2 the attitude P gain. With Table II's
    gains and the shipped inertia: ~9.1 s (roll/pitch poles -0.90, -0.44 +- 0.89j rad/s).
    Missions use it as the default time a reference must be constant before its tracking
    error counts (``logs.flight_data``)."""
    c = cfg.controller
    worst = math.inf
    for j, kp, ki, kd, kp2 in zip(cfg.airframe.inertia_kg_m2, c.rate_kp, c.rate_ki, c.rate_kd, c.attitude_kp):
        roots = np.roots([j + kd, kp + kd * kp2, kp * kp2 + ki, ki * kp2])
        worst = min(worst, float(np.min(np.abs(roots.real))))
    return 4.0 / worst

