"""The two exceptions of GuardVLA, at the bottom of the layers so that every module (io included) can raise
them: a bad config value, and any other user-facing error (the CLI prints either as one line)."""

class ConfigError(ValueError):
    """A config value breaks a rule; the message names the field and the value received."""


class GuardVLAError(RuntimeError):
    """A user-facing error (missing file, wrong checkpoint, ...); the CLI prints it as one line."""
