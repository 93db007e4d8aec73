"""The one error type users see: a message on one line, no traceback (the CLI catches it)."""


class NbpError(Exception):
    """A user-facing problem (bad input, missing file, impossible setting).

    The CLI prints ``error: <message>`` and exits with status 2.
    """
