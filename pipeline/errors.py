"""Errors meant for users: their message says what was wrong and what to do about it.

The CLI prints them as one line without a traceback; the service turns them into
4xx JSON errors.
"""


class Pano3DError(ValueError):
    """Bad input or configuration, explained in the message."""
