"""The one clock: integer microseconds of simulated time.

Physics, bridge, autopilot, logs and missions all count time as ``int`` microseconds since
the start of the simulation (``time_us``). Floating-point seconds appear only inside
numerical integration (``dt_s = dt_us * 1e-6``) and in plots. Nothing in mission logic sleeps on
the wall clock: waits are on sim-time telemetry with sim-time timeouts.
"""

US_PER_S = 1_000_000


def s_to_us(seconds: float) -> int:
    """Seconds -> integer microseconds (rounded to nearest)."""
    return int(round(seconds * US_PER_S))


def us_to_s(time_us: int) -> float:
    """Integer microseconds -> seconds (float, for maths and display only)."""
    return time_us / US_PER_S


def rate_to_period_us(rate_hz: float) -> int:
    """Period [us] of a rate [Hz]; raises ValueError unless it is a whole number of us >= 1."""
    period = US_PER_S / rate_hz
    p = int(round(period))
    if p < 1 or abs(period - p) > 1e-6 * period:
        raise ValueError(f"rate {rate_hz} Hz is not a whole number of microseconds ({period} us)")
    return p
