"""Errors a user can fix, each with a one-line message that names the file or argument and the fix.

Every class derives from `UserError(ValueError)`, so a command-line tool prints them as one line
and exits without a traceback:

```python
try:
    main(argv)
except wpjax.errors.UserError as e:
    raise SystemExit(f"error: {e}") from None
```

Programs that catch `ValueError` keep working: each of these is one.
"""

from __future__ import annotations

__all__ = [
    "UserError",
    "DatasetError",
    "ConfigError",
    "RunDirError",
    "RunDirLocked",
    "RunExists",
    "FingerprintMismatch",
    "CheckpointError",
]


class UserError(ValueError):
    """A mistake in the input (a file, a directory, an argument); the message says the fix."""


class DatasetError(UserError):
    """A dataset file that cannot be read, or inconsistent dataset arrays (the message names
    the file or the array, and the fix)."""


class ConfigError(UserError):
    """A config JSON that does not describe one of wpjax's config classes."""


class RunDirError(UserError):
    """A run directory that `fit` or `load` cannot use as asked."""


class RunDirLocked(RunDirError):
    """Another live process owns the run directory (its lock file names the pid and host)."""


class RunExists(RunDirError):
    """The run directory holds a run and the call asked neither to resume nor to restart it."""


class FingerprintMismatch(RunDirError):
    """The run directory holds a run of other settings; `differences` lists them.

    Attributes: `run_dir` (str), `differences` (list of `wpjax.fingerprint.Difference`).
    """

    def __init__(self, message: str, *, run_dir: str = "", differences: tuple = ()) -> None:
        super().__init__(message)
        self.run_dir = run_dir
        self.differences = list(differences)


class CheckpointError(RunDirError):
    """No intact checkpoint to load, or one whose arrays this wpjax cannot build."""
