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

* Position, outer loop: P on the position error, ``v_sp = Kp2_pos (p_d - p) + v_ff``, with the
  norm clamped to ``velocity_limit_m_s`` (default Table I's maximum vehicle speed, 12 m/s).
* Position, inner loop: PID on the velocity error plus a first-order disturbance observer::

      a_cmd = Kp e_v + Ki int(e_v) - Kd dv/dt - d_f_hat / m,      e_v = v_sp - v
      F_B  = m R^T (a_cmd - g e_z)        (NED: gravity is +g e_z, so this compensates it)

  and the wrench ``[F_B; M_B]`` goes to ``allocator.runtime.Allocator.allocate``.
* Envelope box (``ControllerLimits.envelope_box``, default on): before allocation the
  *manoeuvring* part of the force, ``dF_B = F_B - m R^T (-g e_z) = m R^T a_cmd`` (body axes,
  disturbance compensation included), is clipped to ``|dF_Bj| <= eps`` and the moment demand
  (gyroscopic compensation and observer included) to ``|M_Bj| <= gamma``, j = 1..3, with
  ``eps = cfg.envelope.force_margin_n`` and ``gamma = cfg.envelope.moment_margin_nm``. That is
  exactly the box of the paper's eq. (14) (``-eps <= F_Bj + W_Bj <= eps``, ``-gamma <= M_Bj <=
  gamma``, with ``W_B = m R^T g e_z`` of eq. (12)): whenever the current roll/pitch is inside the
  envelope (chi(phi, theta) <= F_max / (m g)), every demanded wrench is producible by eq. (14)'s
  guarantee and the allocator does not saturate. It is a design rule (the envelope's eps and
  gamma are the controller's authority), not a tuning: a large position step then gives an
  acceleration-limited move (``eps / m`` per body axis) instead of a saturated one. While a
  component is clipped the loop behind it is treated as saturated (anti-windup below).
  ``envelope_box=False`` restores the unclipped demand.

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
  integration) -- the velocity integrator also while any body force component is clipped by the
  envelope box, the rate integrator of axis j while ``M_Bj`` is clipped; both observers are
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

from tiltsil.allocator.minmax import OUT_ACHIEVED as _OA_ACH
from tiltsil.allocator.minmax import allocate_into
from tiltsil.config import VehicleConfig
from tiltsil.frames import quat_angle, quat_error_vector, quat_to_dcm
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

    velocity_limit_m_s: float | None = None  # default cfg.airframe.max_speed_m_s
    body_rate_limit_rad_s: float | None = None  # default cfg.airframe.max_body_rate_rad_s
    derivative: str = "model"  # "model" or "measured" (see module docstring)
    derivative_cutoff_hz: float = 20.0
    rate_integrator_limit_nm: float = 1.0
    velocity_integrator_limit_m_s2: float = 3.0
    # clip the manoeuvring force to +-eps and the moment to +-gamma per body axis (eq. (14))
    envelope_box: bool = True


class _AllocatorLike(Protocol):
    def allocate(self, wrench_frd: np.ndarray) -> Any: ...


# ---------------------------------------------------------------------------------------------
# Compiled kernels (pure functions of arrays; the object below keeps the state)
# ---------------------------------------------------------------------------------------------

# state vector layout
_S_RATE_I = slice(0, 3)  # rate integrator (N m)
_S_VEL_I = slice(3, 6)  # velocity integrator (m/s^2)
_S_ZM = slice(6, 9)  # rotation observer z (N m)
_S_ZF = slice(9, 12)  # translation observer z (N)
_S_DOMEGA = slice(12, 15)  # filtered dOmega/dt
_S_DV = slice(15, 18)  # filtered dv/dt
_S_OMEGA_PREV = slice(18, 21)
_S_V_PREV = slice(21, 24)
_S_DM = slice(24, 27)  # d_m_hat (N m, body)
_S_DF = slice(27, 30)  # d_f_hat (N, world)
# 30:33 previous rate_sp, 33:36 filtered d(rate_sp)/dt, 36:39 previous v_sp, 39:42 d(v_sp)/dt
_N_STATE = 42

# parameter vector layout
# 0:3 rate_kp, 3:6 rate_ki, 6:9 rate_kd, 9:12 att_kp, 12:15 vel_kp, 15:18 vel_ki, 18:21 vel_kd,
# 21:24 pos_kp, 24:27 J, 27 mass, 28 g, 29 tau, 30 vmax, 31 ratemax, 32 lpf_hz, 33 i_rate_lim,
# 34 i_vel_lim, 35 derivative mode (0 model, 1 measured), 36 envelope box (0 off, 1 on),
# 37 eps (N), 38 gamma (N m)
_N_PARAM = 39


@njit(cache=True)
def _control_law(p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first):
    """One control step. Returns (wrench(6), rate_sp(3), vel_sp(3), a_cmd(3), e_att(3),
    clip(4)): ``clip[0]`` 1 if a force component was clipped by the envelope box, ``clip[1:4]``
    1 per clipped moment axis; ``a_cmd`` is the (clipped) commanded acceleration. Updates the
    derivative filters in ``s`` (integrators/observers: :func:`_post_update`)."""
    J = p[24:27]
    m = p[27]
    g = p[28]
    measured = p[35] > 0.5
    # ---- attitude outer loop ----
    e_att = quat_error_vector(q, q_sp)
    rate_sp = np.empty(3)
    rmax = p[31]
    for i in range(3):
        r = p[9 + i] * e_att[i] + omega_ff[i]
        rate_sp[i] = min(rmax, max(-rmax, r))
    # ---- position outer loop ----
    vel_sp = np.empty(3)
    for i in range(3):
        vel_sp[i] = p[21 + i] * (pos_sp[i] - pos[i]) + vel_ff[i]
    vn = math.sqrt(vel_sp[0] ** 2 + vel_sp[1] ** 2 + vel_sp[2] ** 2)
    if vn > p[30]:
        vel_sp *= p[30] / vn
    if first:
        for i in range(3):
            s[18 + i] = omega[i]
            s[21 + i] = vel[i]
            s[30 + i] = rate_sp[i]
            s[36 + i] = vel_sp[i]
    # ---- derivatives (first-order low-pass of finite differences) ----
    a_lpf = dt / (dt + 1.0 / (2.0 * math.pi * p[32]))
    for i in range(3):
        s[12 + i] += a_lpf * ((omega[i] - s[18 + i]) / dt - s[12 + i])
        s[15 + i] += a_lpf * ((vel[i] - s[21 + i]) / dt - s[15 + i])
        s[33 + i] += a_lpf * ((rate_sp[i] - s[30 + i]) / dt - s[33 + i])
        s[39 + i] += a_lpf * ((vel_sp[i] - s[36 + i]) / dt - s[39 + i])
        s[18 + i] = omega[i]
        s[21 + i] = vel[i]
        s[30 + i] = rate_sp[i]
        s[36 + i] = vel_sp[i]
    # ---- rate inner loop: PID on e = Omega_sp - Omega ----
    Jw = np.array([J[0] * omega[0], J[1] * omega[1], J[2] * omega[2]])
    gyro = np.array([Jw[1] * omega[2] - Jw[2] * omega[1], Jw[2] * omega[0] - Jw[0] * omega[2], Jw[0] * omega[1] - Jw[1] * omega[0]])
    moment = np.empty(3)
    for i in range(3):
        e = rate_sp[i] - omega[i]
        kd = p[6 + i]
        if measured:  # de/dt from the differentiated (filtered) measurement
            m_pid = p[i] * e + s[i] + kd * (s[33 + i] - s[12 + i])
        else:  # de/dt = dOmega_sp/dt - m_pid / J  (model), solved for m_pid
            m_pid = (p[i] * e + s[i] + kd * s[33 + i]) * J[i] / (J[i] + kd)
        moment[i] = m_pid - gyro[i] - s[24 + i]
    box = p[36] > 0.5
    clip = np.zeros(4)
    if box:  # eq. (14): |M_Bj| <= gamma
        gam = p[38]
        for i in range(3):
            if moment[i] > gam:
                moment[i] = gam
                clip[1 + i] = 1.0
            elif moment[i] < -gam:
                moment[i] = -gam
                clip[1 + i] = 1.0
    # ---- velocity inner loop: PID on e_v = v_sp - v ----
    a_cmd = np.empty(3)
    for i in range(3):
        e = vel_sp[i] - vel[i]
        kd = p[18 + i]
        if measured:
            a_pid = p[12 + i] * e + s[3 + i] + kd * (s[39 + i] - s[15 + i])
        else:  # de_v/dt = dv_sp/dt - a_pid
            a_pid = (p[12 + i] * e + s[3 + i] + kd * s[39 + i]) / (1.0 + kd)
        a_cmd[i] = a_pid - s[27 + i] / m
    R = quat_to_dcm(q)
    if box:  # eq. (14): |F_Bj + W_Bj| <= eps, i.e. the manoeuvring part m R^T a_cmd clipped
        eps = p[37]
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
            clip[0] = 1.0
            a_cmd = (R @ dfb) / m
        force = np.empty(3)
        for i in range(3):  # gravity compensation m R^T (-g e_z) = -m g R[2, :]
            force[i] = dfb[i] - m * g * R[2, i]
    else:
        f_world = np.array([m * a_cmd[0], m * a_cmd[1], m * (a_cmd[2] - g)])
        force = R.T @ f_world
    wrench = np.empty(6)
    wrench[0:3] = force
    wrench[3:6] = moment
    return wrench, rate_sp, vel_sp, a_cmd, e_att, clip


@njit(cache=True)
def _post_update(p, s, dt, vel, q, omega, rate_sp, vel_sp, achieved, saturated, hold, clip):
    """Integrators and observers, driven by the achieved wrench (see module docstring);
    ``clip`` from :func:`_control_law` conditions the integrators like saturation does."""
    J = p[24:27]
    m = p[27]
    g = p[28]
    tau = p[29]
    if hold:
        for i in range(3):
            s[i] = 0.0
            s[3 + i] = 0.0
            s[24 + i] = 0.0
            s[27 + i] = 0.0
            s[6 + i] = -J[i] * omega[i] / tau
            s[9 + i] = -m * vel[i] / tau
        return
    Jw = np.array([J[0] * omega[0], J[1] * omega[1], J[2] * omega[2]])
    gyro = np.array([Jw[1] * omega[2] - Jw[2] * omega[1], Jw[2] * omega[0] - Jw[0] * omega[2], Jw[0] * omega[1] - Jw[1] * omega[0]])
    R = quat_to_dcm(q)
    f_world = R @ achieved[0:3]
    for i in range(3):
        # rotation observer: dz = -(M + gyro + d_hat)/tau ; d_hat = z + J omega / tau
        s[6 + i] += -dt * (achieved[3 + i] + gyro[i] + s[24 + i]) / tau
        s[24 + i] = s[6 + i] + J[i] * omega[i] / tau
        # translation observer (world frame): m dv/dt = F_world + m g e_z + d
        gz = m * g if i == 2 else 0.0
        s[9 + i] += -dt * (f_world[i] + gz + s[27 + i]) / tau
        s[27 + i] = s[9 + i] + m * vel[i] / tau
        if not saturated:
            if clip[1 + i] < 0.5:
                li = p[33]
                s[i] = min(li, max(-li, s[i] + p[3 + i] * (rate_sp[i] - omega[i]) * dt))
            if clip[0] < 0.5:
                lv = p[34]
                s[3 + i] = min(lv, max(-lv, s[3 + i] + p[15 + i] * (vel_sp[i] - vel[i]) * dt))


# output vector of _control_step: the allocator's block (allocator.minmax.OUT_*) first, then
_O_WRENCH, _O_RATE_SP, _O_VEL_SP, _O_ACMD, _O_DF, _O_DM = 30, 36, 39, 42, 45, 48
_N_OUT = 51


@njit(cache=True)
def _control_step(out, p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first, hold,
                  m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz, kf):
    """One whole control step with the default allocator, in one compiled call: exactly
    :func:`_control_law`, the ``keep`` wrench, :func:`allocator.minmax.allocate_into` and
    :func:`_post_update` as :meth:`FullPoseController.update` calls them one by one.
    Writes ``out`` (see the ``_O_*`` offsets); returns (mode, demand, scale, attitude angle);
    mode -1: the wrench was not finite (integrators and observers not updated)."""
    wrench, rate_sp, vel_sp, a_cmd, _, clip = _control_law(p, s, dt, pos, vel, q, omega, pos_sp, q_sp, vel_ff, omega_ff, first)
    R = quat_to_dcm(q)
    keep = np.empty(6)
    c = -p[27] * p[28]
    for i in range(3):
        keep[i] = c * R[2, i]
        keep[3 + i] = wrench[3 + i]
    mode, demand, scale = allocate_into(out, wrench, keep, True, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz, kf)
    for i in range(6):
        out[_O_WRENCH + i] = wrench[i]
    for i in range(3):
        out[_O_RATE_SP + i] = rate_sp[i]
        out[_O_VEL_SP + i] = vel_sp[i]
        out[_O_ACMD + i] = a_cmd[i]
    if mode < 0:
        return mode, demand, scale, 0.0
    _post_update(p, s, dt, vel, q, omega, rate_sp, vel_sp, out[_OA_ACH:_OA_ACH + 6], mode >= 2, hold, clip)
    for i in range(3):
        out[_O_DF + i] = s[27 + i]
        out[_O_DM + i] = s[24 + i]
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
            from tiltsil.allocator.runtime import allocator_for

            allocator = allocator_for(cfg)
        self.allocator = allocator
        from tiltsil.allocator.runtime import MODES, Allocation, Allocator

        # the default allocator runs inside the controller's compiled step (_control_step)
        self._fused = type(allocator) is Allocator
        self._make_allocation, self._modes = Allocation._make, MODES
        import inspect

        try:
            self._keep_ok = "keep" in inspect.signature(allocator.allocate).parameters
        except (TypeError, ValueError):
            self._keep_ok = False
        c = cfg.controller
        lim = self.limits
        p = np.zeros(_N_PARAM)
        p[0:3], p[3:6], p[6:9] = c.rate_kp, c.rate_ki, c.rate_kd
        p[9:12] = c.attitude_kp
        p[12:15], p[15:18], p[18:21] = c.velocity_kp, c.velocity_ki, c.velocity_kd
        p[21:24] = c.position_kp
        p[24:27] = cfg.airframe.inertia_kg_m2
        p[27] = cfg.airframe.mass_kg
        p[28] = cfg.environment.gravity_m_s2
        p[29] = c.observer_tau_s
        p[30] = lim.velocity_limit_m_s if lim.velocity_limit_m_s is not None else cfg.airframe.max_speed_m_s
        p[31] = lim.body_rate_limit_rad_s if lim.body_rate_limit_rad_s is not None else cfg.airframe.max_body_rate_rad_s
        p[32] = lim.derivative_cutoff_hz
        p[33] = lim.rate_integrator_limit_nm
        p[34] = lim.velocity_integrator_limit_m_s2
        if lim.derivative not in ("model", "measured"):
            raise ValueError(f"derivative = {lim.derivative!r}: expected 'model' or 'measured'")
        p[35] = 1.0 if lim.derivative == "measured" else 0.0
        p[36] = 1.0 if lim.envelope_box else 0.0
        p[37] = cfg.envelope.force_margin_n
        p[38] = cfg.envelope.moment_margin_nm
        self._p = p
        self._default_dt = 1.0 / c.rate_hz
        self.reset()

    def reset(self) -> None:
        self._s = np.zeros(_N_STATE)
        self._last_us: int | None = None
        self._initialised = False

    @property
    def params(self) -> np.ndarray:
        return self._p.copy()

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
        pos_sp = np.asarray(setpoint.position_ned, dtype=float)
        q_sp = np.asarray(setpoint.quat, dtype=float)
        hold = bool(getattr(estimate, "on_ground", False)) and pos_sp[2] > pos[2] - 0.05
        if self._fused:
            return self._update_fused(time_us, dt, s, pos, vel, q, om, pos_sp, q_sp, np.asarray(vff, float), np.asarray(wff, float), first, hold)
        wrench, rate_sp, vel_sp, a_cmd, e_att, clip = _control_law(
            self._p, s, dt, pos, vel, q, om, pos_sp, q_sp, np.asarray(vff, float), np.asarray(wff, float), first
        )
        if self._keep_ok:  # saturation priority: keep gravity compensation and the moment
            keep = np.empty(6)
            keep[0:3] = -self._p[27] * self._p[28] * quat_to_dcm(q)[2, :]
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
            force_disturbance_ned=s[27:30].copy(),
            moment_disturbance_frd=s[24:27].copy(),
            attitude_error_rad=ang,
        )


    def _update_fused(self, time_us, dt, s, pos, vel, q, om, pos_sp, q_sp, vff, wff, first, hold) -> ControlOutput:
        """:meth:`update` with the default ``Allocator``: the same computations in one compiled
        call (:func:`_control_step`), the same outputs."""
        al = self.allocator
        out = np.empty(_N_OUT)
        mode, demand, scale, ang = _control_step(out, self._p, s, dt, pos, vel, q, om, pos_sp, q_sp, vff, wff, first, hold, *al._args, al._kf)
        wrench = out[30:36]
        if mode < 0:
            raise ValueError(f"wrench must be 6 finite numbers, got {wrench.copy()!r}")
        speed = out[16:20]
        tilt = out[12:16]
        alloc = self._make_allocation(
            {
                "f": out[0:8],
                "thrust_n": out[8:12],
                "tilt_rad": tilt,
                "rotor_speed_rad_s": speed,
                "requested_wrench": wrench,
                "achieved_wrench": out[20:26],
                "mode": self._modes[mode],
                "demand_ratio": float(demand),
                "scale": float(scale),
                "thrust_ratio": out[26:30],
            }
        )
        o = _new(ControlOutput)
        o.__dict__.update(
            {
                "time_us": time_us,
                "wrench_frd": wrench,
                "allocation": alloc,
                "motor_speed_rad_s": speed,
                "tilt_rad": tilt,
                "rate_setpoint_frd": out[36:39],
                "velocity_setpoint_ned": out[39:42],
                "accel_command_ned": out[42:45],
                "force_disturbance_ned": out[45:48],
                "moment_disturbance_frd": out[48:51],
                "attitude_error_rad": float(ang),
            }
        )
        return o


_new = object.__new__
_ZERO3 = np.zeros(3)


def attitude_settling_time_s(cfg: VehicleConfig) -> float:
    """2 % settling time [s] of the attitude loop with the config's gains: 4 / |Re p|_min over
    the roots p of each axis' closed-loop characteristic polynomial (module docstring)

        (J + Kd) s^3 + (Kp + Kd Kp2) s^2 + (Kp Kp2 + Ki) s + Ki Kp2,

    J the axis inertia, Kp/Ki/Kd the rate PID and Kp2 the attitude P gain. With Table II's
    gains and the shipped inertia: ~9.1 s (roll/pitch poles -0.90, -0.44 +- 0.89j rad/s).
    Missions use it as the default time a reference must be constant before its tracking
    error counts (``missions.metrics``)."""
    c = cfg.controller
    worst = math.inf
    for j, kp, ki, kd, kp2 in zip(cfg.airframe.inertia_kg_m2, c.rate_kp, c.rate_ki, c.rate_kd, c.attitude_kp):
        roots = np.roots([j + kd, kp + kd * kp2, kp * kp2 + ki, ki * kp2])
        worst = min(worst, float(np.min(np.abs(roots.real))))
    return 4.0 / worst

