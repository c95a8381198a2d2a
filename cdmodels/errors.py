"""cdmodels' errors: the shared hierarchy of both packages (``UserError``: one line, exit code 2)
and the kinds only the models raise.

The policy is gtrefine's (``gtrefine/errors.py``): a user error is raised as one of these classes
where its cause is known (a file, a setting, a checkpoint, a run folder); a bare ``ValueError``
is an internal check, a bug, and keeps its traceback. Each class that replaced a built-in error
also derives from it, so callers catching the built-in still work."""

from gtrefine.api import ConfigError, DatasetError, OutputError, UserError

__all__ = [
    "CheckpointError",
    "CloudError",
    "ConfigError",
    "DatasetError",
    "EncoderError",
    "MissingCloud",
    "MissingSequences",
    "OutputError",
    "RunExists",
    "ScaffoldError",
    "TrainingDiverged",
    "UserError",
]


class EncoderError(UserError, RuntimeError):
    """The chosen encoder cannot be built; the message says what to install or set."""


class ScaffoldError(UserError, ValueError):
    """A scaffold cannot be built from what was given."""


class TrainingDiverged(UserError, RuntimeError):
    """The loss, the gradients (``max_skipped_steps`` steps in a row) or the weights became NaN or
    infinite; the run stopped and its last good checkpoint is kept."""


class CheckpointError(UserError, ValueError):
    """A checkpoint cannot be loaded safely or does not match its configuration."""


class CloudError(UserError, ValueError):
    """A point-cloud file or folder cannot be read, matched frame by frame or written; names it."""


class MissingCloud(CloudError, FileNotFoundError):
    """A cloud file or folder given on the command line is not there."""


class MissingSequences(DatasetError, FileNotFoundError):
    """A split names sequence folders that the data folder does not hold; the message lists both."""


class RunExists(UserError, FileExistsError):
    """A training's --out already holds a run and --resume was not given."""
