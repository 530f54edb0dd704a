"""Exceptions of the strain library.

``InputError`` is a ``ValueError`` so that callers who only know the standard
library still catch it; ``ReadError`` adds the file (and line) that could not
be read.
"""


class InputError(ValueError):
    """Bad data or bad options passed to the library."""


class ReadError(InputError):
    """A file could not be read; the message names the file, line and expectation."""


def describe_exception(e: BaseException) -> str:
    """``Type: message`` for an error message, or ``Type`` alone when the exception has no text
    (never the empty ``ReadError: `` some parsers raise)."""
    text = str(e).strip()
    return f"{type(e).__name__}: {text}" if text else f"{type(e).__name__}, no further detail"
