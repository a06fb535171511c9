"""Bad-input errors of training: each has a one-line message; the CLIs print it and exit 2.

- `TrainConfigError`: a config file, override or value that cannot be used; the message names the key
  (`config key optim.matrix_lr: must be positive, got 0`). Raised by the sections' own checks and,
  for the loader's type and key checks, by `train.config.load_config`.
- `TrainDataError`: the curated data given cannot train this config (no training samples, manifests
  with different descriptors, too few samples for the ranks).

The others a run may end with are `rap_model.checkpoint.CheckpointError` (checkpoints),
`curate.archive.ArchiveError` (unreadable or corrupt curated data) and
`train.distributed.LaunchError` (the launcher's environment).
"""

from rap_model import config_io
from rap_model.config_io import ConfigError


class TrainConfigError(ConfigError):
    """A training config file, override or value that cannot be used; the message names the key."""


class TrainDataError(ValueError):
    """The curated data cannot train this config (one line naming the manifests)."""


def check(condition: bool, key: str, message: str) -> None:
    """A config section's `__post_init__` check of its field `key`: a TrainConfigError unless `condition`
    (`rap_model.config_io.build` puts the section's path in front of the key)."""
    config_io.check(condition, key, message, TrainConfigError)
