"""The tilt-rotor quadrotor simulator: fixed-step RK4 on the integer-microsecond clock.

    sim = Simulator(cfg, rng=np.random.default_rng(seed), wind=None, physics_rate_hz=1000.0)
    sim.command(motor_speed_rad_s, tilt_rad)    # setpoints, (4,) each
    sim.advance(4000)                           # whole physics steps (multiple of sim.period_us)
    s = sim.state                               # VehicleState copy

The physics (rigid body eq. (3), rotor wrench eqs. (6)-(7) from actual rotor speeds and
tilts, drag eq. (4), quadratic wind drag, gyroscopic torque, motor/servo lags, ground contact)
lives in the compiled :mod:`vehicle_model.dynamics`; this class holds the state, sanitises
commands, samples the wind and keeps the clock. The physics itself is deterministic; ``rng``
is kept only so stochastic extensions draw from the injected generator (wind models take
their own generator).
"""

from __future__ import annotations

import numpy as np

from tiltsil.clock import rate_to_period_us
from tiltsil.config import VehicleConfig
from tiltsil.frames import euler_to_quat, quat_to_euler

from . import dynamics as dyn
from .actuators import sanitize_into
from .actuator_map import tilt_max_rad
from .rotor_geometry import geometry_from_config
from .state import NX, OMEGA, POS, QUAT, ROTOR, TILT, VEL, VehicleState, make_state_vector
from .wind import ConstantWind, DrydenWind, GustWind, TurbulentWind, as_wind


class Simulator:
    """Rigid-body tilt-rotor simulator. All arrays SI, NED world / FRD body.

    ``ground``: flat ground at z = 0 (the vehicle starts resting on it). ``wind``: None, a
    3-vector (constant, NED, m/s) or a model with ``velocity_ned(time_us, position_ned)``,
    sampled at the start of every ``wind_period_us`` of simulated time and held in between
    (the specific force reported after ``advance`` uses the wind of the last step)."""

    def __init__(
        self,
        cfg: VehicleConfig,
        rng: np.random.Generator | None = None,
        wind=None,
        physics_rate_hz: float = 1000.0,
        *,
        ground: bool = True,
        wind_period_us: int = 4000,
    ):
        self.cfg = cfg
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.geometry = geometry_from_config(cfg)
        self.period_us = rate_to_period_us(physics_rate_hz)
        self._dt = self.period_us * 1e-6
        self._params = dyn.pack_params(cfg, self.geometry)
        self._wind = as_wind(wind)
        self._wind_const = self._wind is None or isinstance(self._wind, ConstantWind)
        self._wind_steps = max(1, int(wind_period_us) // self.period_us)
        self._ground = bool(ground)
        self._time_us = 0
        self._u = np.zeros(dyn.NU)
        self._cmd_w = self._u[dyn.U_CMD_W : dyn.U_CMD_W + 4]  # views into _u
        self._cmd_t = self._u[dyn.U_CMD_T : dyn.U_CMD_T + 4]
        self._wmax = cfg.rotor.max_speed_rad_s
        self._amax = tilt_max_rad(cfg)
        self._wrap = not cfg.tilt_limited
        self.nonfinite_commands = 0  # total count of NaN/inf command entries replaced
        self.last_touchdown_speed_m_s: float | None = None  # speed at the latest touchdown
        self.reset()

    # ---------------------------------------------------------------- state
    def reset(
        self,
        position_ned=(0.0, 0.0, 0.0),
        velocity_ned=(0.0, 0.0, 0.0),
        quat=(1.0, 0.0, 0.0, 0.0),
        omega_frd=(0.0, 0.0, 0.0),
        rotor_speed_rad_s=(0.0, 0.0, 0.0, 0.0),
        tilt_rad=(0.0, 0.0, 0.0, 0.0),
        time_us: int = 0,
    ) -> None:
        """Set the state (commands = the given actuator states, disturbances cleared). With
        ground enabled, z >= 0 means resting on the ground: z = 0, at rest, roll = pitch = 0."""
        x = make_state_vector(position_ned, velocity_ned, quat, omega_frd, rotor_speed_rad_s, tilt_rad)
        bad = sanitize_into(x[ROTOR], x[TILT], x[ROTOR].copy(), x[TILT].copy(), self._wmax, self._amax, self._wrap)
        assert bad == 0  # make_state_vector already rejected non-finite values
        self._grounded = bool(self._ground and x[2] >= 0.0)
        if self._grounded:
            x[2] = 0.0
            x[VEL] = 0.0
            x[OMEGA] = 0.0
            x[QUAT] = euler_to_quat(0.0, 0.0, quat_to_euler(x[QUAT])[2])
        self._x = x
        self._time_us = int(time_us)
        self._u[:] = 0.0
        self._u[dyn.U_CMD_W : dyn.U_CMD_W + 4] = x[ROTOR]
        self._u[dyn.U_CMD_T : dyn.U_CMD_T + 4] = x[TILT]
        self._update_wind()
        self._sf = dyn.specific_force(self._x, self._u, self._params, self._grounded)

    @property
    def time_us(self) -> int:
        """Sim time [us]."""
        return self._time_us

    @property
    def state(self) -> VehicleState:
        """A copy of the true state at ``time_us``."""
        return VehicleState.from_vector(self._time_us, self._x, self._grounded, self._sf)

    @property
    def on_ground(self) -> bool:
        return self._grounded

    @property
    def rotor_thrust_n(self) -> np.ndarray:
        """(4,) actual thrusts F_i = k_f omega_i^2 [N] from the actual rotor speeds."""
        w = self._x[ROTOR]
        return self.cfg.kf * w * w

    @property
    def wind_ned(self) -> np.ndarray:
        """Wind velocity [m/s, NED] currently applied."""
        return self._u[dyn.U_WIND : dyn.U_WIND + 3].copy()

    @property
    def command_setpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """(motor speed [rad/s], tilt [rad]) setpoints in force (after sanitising)."""
        return self._u[dyn.U_CMD_W : dyn.U_CMD_W + 4].copy(), self._u[dyn.U_CMD_T : dyn.U_CMD_T + 4].copy()

    # ---------------------------------------------------------------- inputs
    def command(self, motor_speed_rad_s, tilt_rad) -> int:
        """Actuator setpoints (4,), (4,) [rad/s], [rad]; clipped to [0, omega_max] and to the
        tilt range (wrapped into (-pi, pi] for an unlimited tilt). Non-finite entries are
        replaced by that channel's previous setpoint; returns how many were replaced (the
        caller reports it; ``nonfinite_commands`` keeps the total)."""
        m = np.asarray(motor_speed_rad_s, dtype=np.float64).reshape(-1)
        t = np.asarray(tilt_rad, dtype=np.float64).reshape(-1)
        if m.shape != (4,) or t.shape != (4,):
            raise ValueError(f"command expects 4 motor speeds and 4 tilts, got {m.shape} and {t.shape}")
        bad = sanitize_into(self._cmd_w, self._cmd_t, m, t, self._wmax, self._amax, self._wrap)
        self.nonfinite_commands += bad
        return bad

    def set_disturbance(self, force_frd_n=(0.0, 0.0, 0.0), moment_frd_nm=(0.0, 0.0, 0.0)) -> None:
        """Body-frame disturbance force d_f [N] and moment d_m [N m] of eq. (3), held until
        changed. Non-finite values raise ValueError (a disturbance is set by tests/missions,
        not by a peer)."""
        f = np.asarray(force_frd_n, dtype=float).reshape(3)
        m = np.asarray(moment_frd_nm, dtype=float).reshape(3)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(m))):
            raise ValueError("disturbance must be finite")
        self._u[dyn.U_DF : dyn.U_DF + 3] = f
        self._u[dyn.U_DM : dyn.U_DM + 3] = m

    # ---------------------------------------------------------------- time
    def advance(self, dt_us: int) -> None:
        """Integrate ``dt_us // period_us`` RK4 steps; ``dt_us`` must be a non-negative
        multiple of ``period_us``."""
        dt_us = int(dt_us)
        if dt_us < 0 or dt_us % self.period_us:
            raise ValueError(f"advance({dt_us}): must be a non-negative multiple of {self.period_us} us")
        steps = dt_us // self.period_us
        x, u, prm, dt, ground = self._x, self._u, self._params, self._dt, self._ground
        while steps > 0:
            if self._wind_const:
                n = steps
            else:
                n = min(steps, self._wind_steps)
                self._update_wind()
            out = dyn.simulate(x, u, prm, dt, n, ground, self._grounded)
            self._grounded = bool(out[0] > 0.5)
            self._sf = out[1:4]
            if out[4] >= 0.0:
                self.last_touchdown_speed_m_s = float(out[4])
            self._time_us += n * self.period_us
            steps -= n

    # ---------------------------------------------------------------- compiled loops
    @property
    def state_finite(self) -> bool:
        """False once the integration has left finite numbers (a diverged flight)."""
        return bool(np.isfinite(self._x).all())

    @property
    def wind_position_free(self) -> bool:
        """True if the wind model ignores the position (None, constant, gust, turbulent, Dryden), so
        :meth:`wind_samples` can draw it ahead of the physics."""
        return self._wind is None or isinstance(self._wind, (ConstantWind, GustWind, TurbulentWind, DrydenWind))

    def loop_handle(self) -> tuple:
        """``(x, u, params, dt_s, ground, grounded, wind_const, wind_steps, omega_max, tilt_max,
        wrap)`` for a compiled loop that runs :func:`dynamics.simulate` itself
        (``missions.fast_loop``): the live state and input vectors (advanced in place) and the
        constants :meth:`command`/:meth:`advance` use. The loop reports back with
        :meth:`loop_done`."""
        return (self._x, self._u, self._params, self._dt, self._ground, self._grounded, self._wind_const, self._wind_steps, self._wmax,
                self._amax, self._wrap)

    def wind_samples(self, t0_us: int, ticks: int, tick_us: int) -> tuple[np.ndarray, int]:
        """The wind [m/s, NED] :meth:`advance` would apply over ``ticks`` calls of
        ``advance(tick_us)`` from ``t0_us``: ``(table (ticks * per_tick, 3), per_tick)``, row
        ``j * per_tick + m`` for the m-th wind period of tick j (same model calls, same order).
        Only for :attr:`wind_position_free` models."""
        steps = int(tick_us) // self.period_us
        per = -(-steps // self._wind_steps)
        if self._wind_const:
            return _NO_WIND_TABLE, per
        import copy

        self._wind_snapshot = (copy.deepcopy(self._wind), int(t0_us), int(tick_us), ticks)
        tab = self._sample_wind(t0_us, ticks, tick_us, steps, per)
        return tab, per

    def wind_used(self, ticks_run: int) -> None:
        """After :meth:`wind_samples`: the loop ran only ``ticks_run`` of the ticks sampled, so
        put the wind model back where ``ticks_run`` calls of :meth:`advance` leave it."""
        snap = getattr(self, "_wind_snapshot", None)
        self._wind_snapshot = None
        if snap is None or ticks_run >= snap[3]:
            return
        self._wind, t0, tick_us, _ = snap
        steps = tick_us // self.period_us
        self._sample_wind(t0, ticks_run, tick_us, steps, -(-steps // self._wind_steps))

    def _sample_wind(self, t0_us, ticks, tick_us, steps, per) -> np.ndarray:
        tab = np.empty((ticks * per, 3))
        r = 0
        for j in range(ticks):
            t = int(t0_us) + j * int(tick_us)
            left = steps
            while left > 0:
                w = np.asarray(self._wind.velocity_ned(t, None), dtype=float).reshape(3)
                if not np.all(np.isfinite(w)):
                    raise ValueError(f"wind model returned a non-finite velocity {w}")
                tab[r] = w
                r += 1
                n = min(left, self._wind_steps)
                t += n * self.period_us
                left -= n
        return tab

    def loop_done(self, time_us: int, grounded: bool, specific_force_frd: np.ndarray, touchdown_speed_m_s: float | None, nonfinite: int) -> None:
        """Take back the clock and flags after a compiled loop advanced ``x`` (see
        :meth:`loop_handle`)."""
        self._time_us = int(time_us)
        self._grounded = bool(grounded)
        self._sf = np.array(specific_force_frd, dtype=float)
        if touchdown_speed_m_s is not None:
            self.last_touchdown_speed_m_s = float(touchdown_speed_m_s)
        self.nonfinite_commands += int(nonfinite)

    def derivative(self) -> np.ndarray:
        """dx/dt (NX,) at the current state and inputs (layout of :mod:`vehicle_model.state`)."""
        return dyn.derivative(self._x, self._u, self._params, self._grounded)

    def _update_wind(self) -> None:
        if self._wind is not None:
            w = np.asarray(self._wind.velocity_ned(self._time_us, self._x[POS].copy()), dtype=float).reshape(3)
            if not np.all(np.isfinite(w)):
                raise ValueError(f"wind model returned a non-finite velocity {w}")
            self._u[dyn.U_WIND : dyn.U_WIND + 3] = w


_NO_WIND_TABLE = np.zeros((0, 3))

__all__ = ["Simulator", "NX", "POS", "VEL", "QUAT", "OMEGA", "ROTOR", "TILT"]
