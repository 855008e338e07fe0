"""Sliding windows of K keyframes with a stride: which keyframes go into the next window."""
from __future__ import annotations

from dsmnet_ros.config import WindowConfig
from dsmnet_ros.pipeline.keyframes import Keyframe


class SlidingWindow:
    """Holds the last K keyframes and says when a window is due.

    The first window runs once K keyframes exist; each later one after ``stride`` new keyframes,
    on the last K keyframes, of which the first ``K - stride`` were refined by the previous window
    (they are the window's fixed anchor, ``Window.n_fixed``). :meth:`flush` gives the trailing
    keyframes that no window has refined yet, padded with refined ones up to K.
    """

    def __init__(self, config: WindowConfig) -> None:
        self.config = config
        self.keyframes: list[Keyframe] = []
        self._new_since_window = 0
        self._windows = 0

    def reset(self) -> None:
        self.keyframes.clear()
        self._new_since_window = 0
        self._windows = 0

    def push(self, keyframe: Keyframe) -> list[Keyframe] | None:
        """Add a keyframe; return the K keyframes of a window when one is due, else None."""
        self.keyframes.append(keyframe)
        self._new_since_window += 1
        K = self.config.size
        del self.keyframes[:-K]
        first_due = self._windows == 0 and len(self.keyframes) == K
        later_due = self._windows > 0 and self._new_since_window >= self.config.stride
        if first_due or later_due:
            self._new_since_window = 0
            self._windows += 1
            return list(self.keyframes)
        return None

    def flush(self) -> list[Keyframe] | None:
        """The last window at end of input, when some keyframes are still unrefined."""
        if self._new_since_window == 0 or not self.keyframes:
            return None
        self._new_since_window = 0
        self._windows += 1
        return list(self.keyframes)
