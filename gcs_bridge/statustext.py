"""STATUSTEXT: how the vehicle explains itself to a person (refusals, events, link trouble).

A text longer than one message's 50 characters goes out in chunks sharing an id, the last
one shorter than 50 (MAVLink 2's rule, which readers join by); the same text is said at most
once per STATUSTEXT_REPEAT_US of simulated time, so a client repeating a refused request
does not flood every ground station.
"""

from __future__ import annotations

from gcs_bridge.codec import mavlink as M

#: The same STATUSTEXT at most once per this interval of simulated time.
STATUSTEXT_REPEAT_US = 1_000_000
STATUSTEXT_CHUNK = 50
STATUSTEXT_MAX_CHUNKS = 4
_REMEMBERED = 256       # texts whose last time is kept: the oldest is forgotten first


class StatusTexts:
    """The STATUSTEXT messages that say a text, rate-limited per text."""

    def __init__(self) -> None:
        self._last_us: dict[str, int] = {}
        self._id = 0

    def messages(self, text: str, severity: int, now_us: int) -> list[M.MAVLink_statustext_message]:
        """The messages saying `text` now; none if it was said less than STATUSTEXT_REPEAT_US ago."""
        last = self._last_us.get(text)
        if last is not None and now_us - last < STATUSTEXT_REPEAT_US:
            return []
        # Re-inserted, so the dict runs oldest first: past _REMEMBERED texts the oldest is forgotten
        # (one said over a second ago, unless more than _REMEMBERED differ within one second).
        self._last_us.pop(text, None)
        self._last_us[text] = now_us
        if len(self._last_us) > _REMEMBERED:
            del self._last_us[next(iter(self._last_us))]
        data = text.encode("ascii", errors="replace")[: STATUSTEXT_CHUNK * STATUSTEXT_MAX_CHUNKS]
        if len(data) <= STATUSTEXT_CHUNK:
            return [M.MAVLink_statustext_message(severity, data, 0, 0)]
        self._id = self._id % 0xFFFF + 1
        chunks = [data[i:i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")      # the reader sees the end at the first chunk shorter than 50
        return [M.MAVLink_statustext_message(severity, c, self._id, i) for i, c in enumerate(chunks)]
