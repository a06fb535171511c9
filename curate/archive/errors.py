"""The archive's one error type."""

from ..errors import CurationError


class ArchiveError(CurationError):
    """A sample, shard or manifest is malformed, corrupt, truncated or inconsistent."""
