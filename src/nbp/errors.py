"""The one error type users see: a message on one line, no traceback (the CLI catches it)."""


class NbpError(Exception):
    """A user-facing problem (bad input, missing file, impossible setting).

    The CLI prints ``error: <message>`` and exits with status 2.
    """


class NbpWarning(UserWarning):
    """Something that may be a mistake in the user's input, though the work can go on.

    The CLI (and its worker processes) print ``warning: <message>`` on one line."""


def show_warnings_as_lines() -> None:
    """Print :class:`NbpWarning` as ``warning: <message>`` on stderr (no file and line of the
    code that warned); other warnings as Python prints them."""
    import sys
    import warnings

    default = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, NbpWarning):
            print(f"warning: {message}", file=file or sys.stderr)
        else:
            default(message, category, filename, lineno, file, line)

    if getattr(warnings.showwarning, "_nbp", False):
        return
    show._nbp = True
    warnings.showwarning = show
