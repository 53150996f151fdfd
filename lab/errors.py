"""The exception hierarchy of kinelab and the exit codes the CLI maps them to.

Every error a user can cause (a bad rig file, a session of the wrong schema, a
missing run) is raised as a subclass of :class:`LabError`. The CLI catches
``LabError`` and prints ``error: <message>`` without a traceback, then exits with
the class's ``exit_code``. Anything else that escapes is a bug in kinelab and
exits with :data:`INTERNAL_ERROR_EXIT_CODE` and a traceback.

This module is the one place where exit codes are defined; the README's table
is checked against :data:`EXIT_CODES` by the test suite.
"""

from __future__ import annotations

#: Exit code of an unexpected exception (a bug, not a user mistake); BSD's EX_SOFTWARE.
INTERNAL_ERROR_EXIT_CODE = 70
#: Exit code when the user interrupts a command (Ctrl-C), as shells report SIGINT.
INTERRUPTED_EXIT_CODE = 130
#: Exit code for a wrong command line (unknown option, missing argument); typer/click's own.
USAGE_EXIT_CODE = 2


class LabError(Exception):
    """Base class of every error caused by input, configuration or the environment.

    Parameters
    ----------
    message
        A complete sentence for the user: which file, which field, what was
        expected and what was found.
    """

    exit_code: int = 1
    summary: str = "failed"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:
        return self.message


class ConfigError(LabError):
    """A rig file, skeleton definition or other human-written configuration is invalid."""

    exit_code = 3
    summary = "invalid configuration file"


class RigFileError(ConfigError):
    """A rig file (TOML) cannot be read or does not match the rig schema."""


class SkeletonDefinitionError(ConfigError):
    """A skeleton definition file is malformed or describes an impossible skeleton."""


class SessionError(LabError):
    """A session file cannot be used as asked."""

    exit_code = 4
    summary = "session file problem"


class NotASessionError(SessionError):
    """The file is not a kinelab session (not HDF5, or lacks the session schema attributes)."""


class SchemaVersionError(SessionError):
    """The session was written with a schema major version this kinelab cannot read."""


class RunExistsError(SessionError):
    """A derived run of that name already exists and overwriting was not requested."""


class MissingDataError(SessionError):
    """A dataset or run that a step needs is not in the session."""


class InputDataError(LabError):
    """A data file given to a command (labels, detections, calibration) is malformed."""

    exit_code = 5
    summary = "invalid input data"


class HardwareError(LabError):
    """A device is missing, unresponsive, or behaves outside its protocol."""

    exit_code = 6
    summary = "hardware problem"


class DependencyError(LabError):
    """A dependency is not installed: an optional one (an extra such as ``kinelab[basler]``), or
    one a session's data need (``hdf5plugin`` for Blosc-compressed frames)."""

    exit_code = 7
    summary = "missing dependency"


class NumericalError(LabError):
    """A computation could not produce a trustworthy result (diverged, singular, non-finite)."""

    exit_code = 8
    summary = "numerical failure"


class DataLossError(LabError):
    """A recording lost data (frames, triggers, samples) and losses were not allowed."""

    exit_code = 9
    summary = "data were lost"


#: Every exit code the ``lab`` command can return, with its meaning. The one table.
EXIT_CODES: dict[int, str] = {
    0: "success",
    LabError.exit_code: "other error caused by input or environment",
    USAGE_EXIT_CODE: "wrong command line (unknown option, missing argument)",
    ConfigError.exit_code: "invalid rig file or skeleton definition",
    SessionError.exit_code: "session file problem (not a session, unknown schema, run exists, data missing)",
    InputDataError.exit_code: "invalid input data file",
    HardwareError.exit_code: "hardware problem (device missing, unresponsive, protocol violation)",
    DependencyError.exit_code: "dependency missing (install the named extra or package, e.g. hdf5plugin for "
                               "Blosc-compressed frames)",
    NumericalError.exit_code: "numerical failure (diverged, singular, non-finite result)",
    DataLossError.exit_code: "recording lost data and losses were not allowed",
    INTERNAL_ERROR_EXIT_CODE: "internal error (a bug in kinelab: please report it with the traceback)",
    INTERRUPTED_EXIT_CODE: "interrupted by the user (Ctrl-C)",
}


def exit_code_for(error: BaseException) -> int:
    """Return the process exit code for an exception that ended a command.

    Parameters
    ----------
    error
        The exception that escaped the command.

    Returns
    -------
    int
        ``error.exit_code`` for a :class:`LabError`, 130 for ``KeyboardInterrupt``,
        otherwise :data:`INTERNAL_ERROR_EXIT_CODE`.
    """
    if isinstance(error, LabError):
        return error.exit_code
    if isinstance(error, KeyboardInterrupt):
        return INTERRUPTED_EXIT_CODE
    return INTERNAL_ERROR_EXIT_CODE
