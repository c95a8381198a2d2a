"""cdmodels' errors: the shared hierarchy of both packages (``UserError``: one line, exit code 2)
and the kinds only the models raise."""

from gtrefine.api import ConfigError, DatasetError, OutputError, UserError

__all__ = ["CheckpointError", "ConfigError", "DatasetError", "EncoderError", "OutputError", "ScaffoldError",
           "TrainingDiverged", "UserError"]


class EncoderError(UserError, RuntimeError):
    """The chosen encoder cannot be built; the message says what to install or set."""


class ScaffoldError(UserError, ValueError):
    """A scaffold cannot be built from what was given."""


class TrainingDiverged(UserError, RuntimeError):
    """The loss, the gradients (``max_skipped_steps`` steps in a row) or the weights became NaN or
    infinite; the run stopped and its last good checkpoint is kept."""


class CheckpointError(UserError, ValueError):
    """A checkpoint cannot be loaded safely or does not match its configuration."""
