"""User-facing errors: the command line prints them as one line and exits non-zero."""


class VpnavError(Exception):
    """A problem with the user's input (a file, an id, an option), reported without a traceback."""
