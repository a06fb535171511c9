"""Errors with a one-line message naming the file, frame or field at fault."""

from rap_model.config_io import ConfigError


class CurationError(Exception):
    """Bad input or configuration; the CLI prints the message on one line and exits non-zero."""


class CurateConfigError(CurationError, ConfigError):
    """A curation config file, `--set` override or value that cannot be used; the message names the key."""


class FrameError(CurationError):
    """A single frame cannot be used (empty, non-finite, unreadable); `--on-error skip` may skip it."""

    def __init__(self, message: str, sequence: str | None = None, frame: int | None = None):
        super().__init__(message)
        self.sequence = sequence
        self.frame = frame
