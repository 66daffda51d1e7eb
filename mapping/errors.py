"""The one error type for bad user input; the CLI turns it into one line and exit code 2."""

from __future__ import annotations

import errno
from pathlib import Path

# A full disk (or quota) is the user's to mend, like bad input: one line and exit code 2.
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
NO_SPACE_PROBLEM = (
    "no space left on the device: free some and rerun (the stages that finished are kept)"
)


class InputError(Exception):
    """Bad input from the user: names the file (and line, for text formats) and the problem."""

    def __init__(self, path: str | Path, problem: str, line: int | None = None) -> None:
        self.path = Path(path)
        # One line whatever the message quotes (a library's multi-line error, an array's repr).
        self.problem = " ".join(str(problem).split())
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        where = f"{self.path}:{self.line}" if self.line is not None else f"{self.path}"
        return f"{where}: {self.problem}"

    def __reduce__(self):
        # Rebuilt from its parts when it crosses a process boundary (a rendering worker's).
        return (InputError, (self.path, self.problem, self.line))


class InputWarning(UserWarning):
    """Input ssod can go on with, but the user should hear about (a dropped duplicate, a gap)."""
