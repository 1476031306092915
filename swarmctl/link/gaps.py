"""The long gaps of one stream of frames, sent or received.

Both directions of a vehicle's link ask the same question of their recent past: was
there a gap, ended after some instant or still open, long enough to explain why the
vehicle left its velocity mode? Our setpoints (``Vehicle.stream_gap``: our own stream
stalled) and its positions (``Telemetry.silence_since``: the link went quiet) each keep
a :class:`GapLog`. Only gaps of several usual intervals are kept, so the log stays a
few entries long and asking it costs nothing per control tick for a thousand vehicles.
"""

from __future__ import annotations

from collections import deque

#: Gaps shorter than this (wall s) are never kept, whatever the usual interval.
GAP_NOTED = 0.05
#: ... nor gaps of up to this many usual intervals (a frame or two lost, jitter).
USUAL_GAPS = 3.0


class GapLog:
    """The recent long gaps of one stream: ``note`` each gap as a frame ends it,
    ``longest`` when asked. The caller keeps the latest frame's time (it has its own
    uses for it) and so says what gap is open now."""

    def __init__(self, size: int = 16) -> None:
        #: (wall time a long gap ended, its length in wall s), the recent ones.
        self.gaps: deque[tuple[float, float]] = deque(maxlen=size)

    def note(self, gap: float, now: float, usual: float) -> bool:
        """A frame at ``now`` (wall) ended a ``gap`` (wall s); it is kept, and True
        returned, when longer than GAP_NOTED and USUAL_GAPS x ``usual``."""
        if gap > GAP_NOTED and gap > USUAL_GAPS * usual:
            self.gaps.append((now, gap))
            return True
        return False

    def longest(
        self, since: float, open_gap: float = 0.0, now: float = 0.0, merge: float = 0.0
    ) -> float:
        """The longest gap kept that ended after ``since`` (wall), or ``open_gap`` (the
        one still open at ``now``, wall s) if longer.

        With ``merge`` (wall s), gaps less than that apart count as one, from the start
        of the first to the end of the last: a fade that lets one frame through in a
        blip shorter than the other direction's period silences that direction for the
        whole span, so for an autopilot's setpoint timeout it is one silence.
        """
        if not self.gaps:  # the usual case
            return open_gap

        def joins(start: float) -> bool:  # a gap from ``start`` on joins the run before
            return merge > 0 and run_end is not None and start - run_end < merge

        worst, run_start, run_end = 0.0, 0.0, None
        for end, g in self.gaps:
            if not joins(end - g):
                run_start = end - g
            run_end = end
            if end >= since:
                worst = max(worst, end - run_start)
        if open_gap > 0:
            worst = max(worst, now - run_start if joins(now - open_gap) else open_gap)
        return worst

    def __iter__(self):
        return iter(self.gaps)
