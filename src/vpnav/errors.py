"""User-facing errors: the command line prints them as one line and exits non-zero."""


class VpnavError(Exception):
    """A problem with the user's input (a file, an id, an option), reported without a traceback."""


SHORT_VALUE = 60
"""Characters of a user value (an id, a path) that a message quotes before cutting it with '...'."""
LONG_VALUE = 300
"""The same for a list of values or a quoted exception message."""


def shorten(value: object, limit: int = SHORT_VALUE) -> str:
    """`value` as text, cut to its first `limit` characters plus '...' when longer: messages quote user values
    through it, so a huge id cannot turn a one-line error into pages."""
    text = str(value)
    return text if len(text) <= limit else text[:limit] + "..."
