"""Progress bars of the command-line tools: tqdm on stderr, or a silent stand-in (--quiet)."""
from __future__ import annotations

import sys
from typing import Any


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(total: int, enabled: bool, *, unit: str, desc: str | None = None) -> Any:
    """A tqdm bar over ``total`` items when ``enabled``, else an object with the same update/close."""
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, mininterval=0.5, dynamic_ncols=True)
