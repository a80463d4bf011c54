"""What this process keeps of its sessions so a step skips SQL and the lesson index: the episode state after
each session's last step decided here, and the lessons fetched when it started."""

from __future__ import annotations

from collections import OrderedDict

from app.core.episode import EpisodeState
from app.core.policy import LessonContext


class StateCache:
    """The episode state after each session's last step decided here, so the next step (and finish) skip
    reading and validating it from SQL. An entry is only a shortcut: the write transaction still checks
    step_count and status (another API process may have moved the session on), and a mismatch drops it."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[str, tuple[int, EpisodeState]] = OrderedDict()

    def get(self, session_id: str, step_index: int) -> EpisodeState | None:
        item = self._items.get(session_id)
        if item is None or item[0] != step_index or item[1].status != "active":
            return None  # SQL answers replays, and steps after a stop
        self._items.move_to_end(session_id)
        return item[1]

    def put(self, session_id: str, next_index: int, state: EpisodeState) -> None:
        self._items[session_id] = (next_index, state)
        self._items.move_to_end(session_id)
        while len(self._items) > self.size:
            self._items.popitem(last=False)

    def latest(self, session_id: str) -> tuple[int, EpisodeState] | None:
        """(steps decided, state) of the session's last step decided here, whatever its status."""
        return self._items.get(session_id)

    def drop(self, session_id: str) -> None:
        self._items.pop(session_id, None)


class SessionLessons:
    """The lessons fetched for each session when it started: its instruction fixes them, as it fixes the
    experiences retrieved then, so its steps never wait on the lesson index (on step 0 that query was three
    quarters of the step's time). A session this process did not start (another API process, a restart)
    asks the retriever at each step instead, whose own cache answers."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[str, LessonContext] = OrderedDict()

    def get(self, session_id: str) -> LessonContext | None:
        return self._items.get(session_id)

    def put(self, session_id: str, lessons: LessonContext) -> None:
        self._items[session_id] = lessons
        while len(self._items) > self.size:
            self._items.popitem(last=False)

    def drop(self, session_id: str) -> None:
        self._items.pop(session_id, None)
