"""The one error type users see: a message on one line, no traceback (the CLI catches it)."""


class NbpError(Exception):
    """A user-facing problem (bad input, missing file, impossible setting).

    The CLI prints ``error: <message>`` and exits with status 2.
    """


class NbpWarning(UserWarning):
    """Something that may be a mistake in the user's input, though the work can go on.

    The CLI (and its worker processes) print ``warning: <message>`` on one line."""


def show_warnings_as_lines() -> None:
    """Format :class:`NbpWarning` as ``warning: <message>`` (no file and line of the code that
    warned) wherever Python prints warnings; other warnings as Python formats them. Only the
    formatting changes, so ``warnings.catch_warnings(record=True)`` still records them."""
    import warnings

    default = warnings.formatwarning
    if getattr(default, "_nbp", False):
        return

    def formatted(message, category, filename, lineno, line=None):
        if issubclass(category, NbpWarning):
            return f"warning: {message}\n"
        return default(message, category, filename, lineno, line)

    formatted._nbp = True
    warnings.formatwarning = formatted
