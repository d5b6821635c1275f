"""A record's two time fields: ``created`` (when its run wrote it) and ``wall_time``
(the seconds its training took), checked as a reader of the record can check them.

``created`` is an ISO 8601 date and time with its UTC offset, as the runner writes it
(``2026-12-22T01:37:16+00:00``), and not later than now, beyond :data:`CLOCK_SKEW`
(the clocks of the machine that ran and the one that reads may differ by that much).

``wall_time`` is a finite number of seconds, at least 0, and not more than the time
from :data:`EARLIEST_RUN` to ``created``: a run cannot have started before taco-bench
existed, so no run has taken longer than that. The bound needs nothing but the record
and grows with the project; a record claiming more was not written by a run.
"""

from __future__ import annotations

import math
import re
from datetime import datetime, timedelta, timezone

# taco-bench's first commit (02cf13d): no run of it can have started before
EARLIEST_RUN = datetime(2026, 12, 14, 18, 43, 41, tzinfo=timezone.utc)
CLOCK_SKEW = timedelta(minutes=10)
# YYYY-MM-DDTHH:MM:SS[.ffffff] and an offset (Z or +HH:MM): what datetime.isoformat writes
_ISO = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d{1,6})?(Z|[+-]\d{2}:\d{2})")

Problem = tuple[str, str]  # (field, reason)


def parse_created(text: str) -> datetime | str:
    """``created`` as an aware datetime, or why it is none."""
    if not _ISO.fullmatch(text):
        return (f"{text[:40]!r} is not an ISO 8601 time with its UTC offset, as runs write "
                "it (e.g. 2026-12-22T01:37:16+00:00)")
    try:
        return datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError as err:  # 2026-13-40T...: the right shape, no such date
        return f"{text!r} is no date and time ({err})"


def check_times(created: str, wall_time: float, now: datetime | None = None
                ) -> list[Problem]:
    """What is wrong with a record's ``created`` and ``wall_time``."""
    now = now or datetime.now(timezone.utc)
    when = parse_created(created)
    if isinstance(when, str):
        return [("created", when)]
    if when > now + CLOCK_SKEW:
        return [("created", f"{created} is in the future (it is now "
                 f"{now.isoformat(timespec='seconds')}): a record is written when its run "
                 "ends")]
    if when < EARLIEST_RUN:
        return [("created", f"{created} is before taco-bench's first version "
                 f"({EARLIEST_RUN.isoformat()}), so no run of it wrote this record")]
    if not math.isfinite(wall_time) or wall_time < 0:
        return [("wall_time", f"must be a finite number of seconds >= 0, got {wall_time!r}")]
    most = (when - EARLIEST_RUN).total_seconds()
    if wall_time > most:
        return [("wall_time", f"{wall_time:.6g} s is longer than the {most:.0f} s from "
                 f"taco-bench's first version ({EARLIEST_RUN.isoformat()}) to the record's "
                 f"created time {created}, so no run of it took that long")]
    return []
