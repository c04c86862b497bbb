"""User-facing errors: one line naming what was wrong, never a traceback."""


class TiltsilError(Exception):
    """An error caused by user input (a file, a flag, a peer). The CLI prints ``str(e)`` on one line."""


class ConfigError(TiltsilError):
    """A vehicle or mission file is malformed: the message names the file, the key and the value."""
