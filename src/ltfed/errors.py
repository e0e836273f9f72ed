"""Typed errors raised at ltfed's boundaries (files, configs, user input).

Each message names the file or field at fault and says what to fix; the CLI turns any
`LtfedError` into one line on stderr and a non-zero exit code.
"""


class LtfedError(Exception):
    """Base class of every error ltfed reports to a user."""


class ConfigError(LtfedError):
    """An unknown key, a wrong type or an out-of-range value in a config."""


class DataError(LtfedError):
    """Missing, corrupt or inconsistent input data (frames, labels, arrays)."""


class CheckpointError(LtfedError):
    """A run directory or checkpoint that cannot be read back."""


class TransportError(LtfedError):
    """A federation peer that cannot be reached: a rank exited, hung past the timeout, or never joined."""


class RunFolderError(LtfedError):
    """A run folder that another process is writing, that already holds a run, or that cannot be resumed."""


class TrainingDiverged(LtfedError):
    """The training loss became NaN, infinite or exploded. `last_finite` is the state dict of the last epoch that
    ended finite (the best validated one so far) and `last_finite_epoch` its number, where one did; the run keeps
    it apart from its models (`<run>/diverged/`), marked as diverged."""

    def __init__(self, message: str, *, last_finite: dict | None = None, last_finite_epoch: int = 0) -> None:
        super().__init__(message)
        self.last_finite, self.last_finite_epoch = last_finite, last_finite_epoch
