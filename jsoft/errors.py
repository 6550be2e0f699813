"""The project's exception types.

Every reader raises `InputError` (or a subclass) with one line that names the file, what is wrong and,
where it helps, what was expected. The CLI prints that line and exits non-zero instead of a traceback.
"""
from __future__ import annotations

import os


class JsoftError(Exception):
    """Base class of every error jsoft raises on purpose."""


class InputError(JsoftError, ValueError):
    """A file or value given to jsoft is missing, malformed or inconsistent."""

    def __init__(self, path: str | os.PathLike | None, problem: str, expected: str | None = None):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        self.expected = expected
        msg = problem if self.path is None else f"{self.path}: {problem}"
        if expected:
            msg += f" (expected {expected})"
        super().__init__(one_line(msg))


def one_line(text: str, limit: int = 500) -> str:
    """`text` on one line and at most `limit` characters: the CLI prints errors as a single line, and a
    message quoting a damaged file (a token, a library's multi-line error) must not break that."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def describe(err: BaseException, limit: int = 160) -> str:
    """'TypeName: message' of a library exception, short, for the parenthesis of an InputError."""
    return one_line(f"{type(err).__name__}: {err}", limit)


class ConfigError(InputError):
    """A config key is unknown, of the wrong type or has an impossible value."""


class StageOrderError(JsoftError):
    """A stage was asked to run before the stage whose outputs it reads."""


class NumericalError(JsoftError, FloatingPointError):
    """A loss, gradient, solve or simulation became non-finite or blew up."""
