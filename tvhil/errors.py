"""The one exception hierarchy of tvhil: every error a user can cause is a TvhilError, which the CLI prints as one
line on stderr with a non-zero exit status. Design notes: docs/design/core.md."""


class TvhilError(Exception):
    """Base of every error tvhil raises on purpose."""

    exit_code: int = 2


class ConfigError(TvhilError):
    """A configuration or parameter file is missing, malformed or names a bad key or value."""


class UsageError(TvhilError):
    """A command-line option or argument is invalid."""


class DbcError(TvhilError):
    """A DBC file does not parse or lacks a message or signal tvhil needs."""


class CodecError(TvhilError):
    """A value cannot be encoded into, or a frame cannot be decoded from, the DBC layout."""


class BusError(TvhilError):
    """A CAN bus cannot be opened, or went away."""

    exit_code = 3


class LogFormatError(TvhilError):
    """A CAN log file cannot be read or written."""


class ModelError(TvhilError):
    """The simulated car's state left the finite numbers: its parameters make the model diverge."""


class SolverError(TvhilError):
    """The QP solver could not be set up."""
