"""tiltsil: tools for fully-actuated tilt-rotor quadrotors (shared core: config, frames, clock)."""

__version__ = "0.1.0"
