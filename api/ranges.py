"""HTTP Range requests (RFC 9110 section 14): one byte range per request."""

from __future__ import annotations

import re

from api.errors import ApiError

_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """(first, last) inclusive byte positions, None to send the whole file, or a 416
    ApiError when the range lies outside the file.

    Headers this server does not handle (other units, several ranges, bad syntax) are
    ignored, as RFC 9110 allows: the client gets the whole file with 200.
    """
    if not header:
        return None
    m = _RANGE.match(header.strip())
    if not m or (not m.group(1) and not m.group(2)):
        return None
    first, last = m.group(1), m.group(2)
    if not first:  # suffix range: the last N bytes
        n = int(last)
        if n == 0 or size == 0:
            raise _unsatisfiable(size)
        return max(0, size - n), size - 1
    start = int(first)
    end = min(int(last), size - 1) if last else size - 1
    if last and int(last) < start:
        return None
    if start >= size:
        raise _unsatisfiable(size)
    return start, end


def _unsatisfiable(size: int) -> ApiError:
    return ApiError(
        416,
        "range_not_satisfiable",
        f"the requested range is outside the file ({size} bytes)",
        {"Content-Range": f"bytes */{size}"},
    )
