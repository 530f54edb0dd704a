"""Exceptions of the strain library.

``InputError`` is a ``ValueError`` so that callers who only know the standard
library still catch it; ``ReadError`` adds the file (and line) that could not
be read.
"""


class InputError(ValueError):
    """Bad data or bad options passed to the library."""


class ReadError(InputError):
    """A file could not be read; the message names the file, line and expectation."""


def did_you_mean(name, choices) -> str:
    """`` (did you mean 'E12'?)`` for the closest of ``choices`` to ``name``, or ``""``.

    A case-insensitive exact match wins (``e12`` -> ``E12``), then :mod:`difflib`'s
    closest matches (at most three).
    """
    import difflib

    choices = [str(c) for c in choices]
    text = str(name)
    close = [c for c in choices if c.lower() == text.lower()]
    if not close:
        lower = {c.lower(): c for c in choices}
        close = [lower[c] for c in difflib.get_close_matches(text.lower(), list(lower), n=3, cutoff=0.6)]
    if not close:
        return ""
    return " (did you mean " + " or ".join(repr(c) for c in close) + "?)"


def describe_exception(e: BaseException) -> str:
    """``Type: message`` for an error message, or ``Type`` alone when the exception has no text
    (never the empty ``ReadError: `` some parsers raise)."""
    text = str(e).strip()
    return f"{type(e).__name__}: {text}" if text else f"{type(e).__name__}, no further detail"
