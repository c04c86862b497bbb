"""Checked ``argparse`` types: each refuses a bad value with one :class:`TiltsilError` line
naming the flag and the value (the ``tiltsil`` entry point prints it, exit 2).

    p.add_argument("--seed", type=argtypes.seed("--seed"))
    p.add_argument("--sim-port", type=argtypes.port("--sim-port"))
"""

from __future__ import annotations

from typing import Callable

from .errors import TiltsilError

SEED_MAX = 2 ** 63 - 1


def integer(flag: str, lo: int, hi: int, what: str = "an integer") -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(str(text).strip(), 10)
        except ValueError:
            raise TiltsilError(f"{flag} {text!r}: expected {what} in [{lo}, {hi}]") from None
        if not lo <= v <= hi:
            raise TiltsilError(f"{flag} {text}: outside [{lo}, {hi}]")
        return v

    parse.__name__ = "int"  # argparse names the type in its own messages
    return parse


def seed(flag: str = "--seed") -> Callable[[str], int]:
    """A random seed: a whole number 0 .. 2**63 - 1 (numpy's SeedSequence takes no negatives)."""
    return integer(flag, 0, SEED_MAX, "a whole-number seed")


def port(flag: str, allow_zero: bool = False) -> Callable[[str], int]:
    """A TCP/UDP port 1..65535 (0 too with ``allow_zero``: "none" or "any", as the flag says)."""
    return integer(flag, 0 if allow_zero else 1, 65535, "a port number")
