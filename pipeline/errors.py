"""Errors meant for users: their message says what was wrong and what to do about it.

The CLI prints them as one line without a traceback; the service turns them into
4xx JSON errors.
"""


class Pano3DError(ValueError):
    """Bad input or configuration, explained in the message."""


#: The depth input as messages name it. Messages name config keys (`depth.backend=auto`),
#: which the CLI's --set and the service's options share, and inputs by both their names.
DEPTH_INPUT = "the panorama's depth (--depth FILE; the service's depth field)"
