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
    """The training loss became NaN or infinite: nothing of that model is saved."""
