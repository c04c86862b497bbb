"""Vehicle state: the flat float64 vector the compiled kernels integrate, and its typed copy.

Layout of the state vector ``x`` (``NX = 21``), all SI, frames of :mod:`tiltsil.frames`:

| slice        | quantity                                   | unit  | frame        |
|--------------|--------------------------------------------|-------|--------------|
| ``POS``      | position of the centre of gravity          | m     | NED          |
| ``VEL``      | velocity                                   | m/s   | NED          |
| ``QUAT``     | attitude q = [w, x, y, z], body FRD -> NED | -     | -            |
| ``OMEGA``    | body rates Omega (eq. (3))                 | rad/s | FRD          |
| ``ROTOR``    | actual rotor speeds omega_1..4 (>= 0)      | rad/s | -            |
| ``TILT``     | actual tilt angles alpha_1..4              | rad   | (-pi, pi]    |
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltsil.records import fast_instance

POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
OMEGA = slice(10, 13)
ROTOR = slice(13, 17)
TILT = slice(17, 21)
NX = 21

# integer offsets, for the numba kernels (module globals are compile-time constants there)
I_POS, I_VEL, I_QUAT, I_OMEGA, I_ROTOR, I_TILT = 0, 3, 6, 10, 13, 17


def make_state_vector(
    position_ned=(0.0, 0.0, 0.0),
    velocity_ned=(0.0, 0.0, 0.0),
    quat=(1.0, 0.0, 0.0, 0.0),
    omega_frd=(0.0, 0.0, 0.0),
    rotor_speed_rad_s=(0.0, 0.0, 0.0, 0.0),
    tilt_rad=(0.0, 0.0, 0.0, 0.0),
) -> np.ndarray:
    """A state vector ``x`` (NX,) from its parts; the quaternion is normalised."""
    x = np.zeros(NX)
    x[POS] = position_ned
    x[VEL] = velocity_ned
    q = np.asarray(quat, dtype=float)
    x[QUAT] = q / np.linalg.norm(q)
    x[OMEGA] = omega_frd
    x[ROTOR] = rotor_speed_rad_s
    x[TILT] = tilt_rad
    if not np.all(np.isfinite(x)):
        raise ValueError("state must be finite")
    return x


@dataclass(frozen=True)
class VehicleState:
    """A snapshot (copies, never views of the simulator's arrays) of the true vehicle state.

    ``specific_force_frd`` [m/s^2] is (total non-gravitational force)/m in the body frame, what
    an ideal accelerometer reads: about [0, 0, -g] at rest on the ground, 0 in free fall.
    """

    time_us: int
    position_ned: np.ndarray  # (3,) m
    velocity_ned: np.ndarray  # (3,) m/s
    quat: np.ndarray  # (4,) [w, x, y, z], FRD -> NED
    omega_frd: np.ndarray  # (3,) rad/s
    rotor_speed_rad_s: np.ndarray  # (4,) rad/s
    tilt_rad: np.ndarray  # (4,) rad
    on_ground: bool
    specific_force_frd: np.ndarray  # (3,) m/s^2

    @classmethod
    def from_vector(cls, time_us: int, x: np.ndarray, on_ground: bool, specific_force_frd: np.ndarray) -> "VehicleState":
        x = np.array(x, dtype=float)  # one private copy; its disjoint slices are the fields
        # runs every control tick: tiltsil.records.fast_instance (~2.7 -> ~1.3 us)
        return fast_instance(
            cls,
            {
                "time_us": int(time_us),
                "position_ned": x[POS],
                "velocity_ned": x[VEL],
                "quat": x[QUAT],
                "omega_frd": x[OMEGA],
                "rotor_speed_rad_s": x[ROTOR],
                "tilt_rad": x[TILT],
                "on_ground": bool(on_ground),
                "specific_force_frd": np.array(specific_force_frd, dtype=float),
            },
        )

    def to_vector(self) -> np.ndarray:
        """The flat state vector (NX,) of this snapshot."""
        return make_state_vector(
            self.position_ned, self.velocity_ned, self.quat, self.omega_frd, self.rotor_speed_rad_s, self.tilt_rad
        )
