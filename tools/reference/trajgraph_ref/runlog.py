"""The line logger of long runs (train, pretrain-ma): every line to stdout and, when a path is given, appended to
that file and flushed at once, so a killed run keeps everything it said."""

from __future__ import annotations

from typing import Callable, Optional


def run_log(path: Optional[str]) -> Callable[[str], None]:
    log = open(path, "a") if path else None

    def say(line: str) -> None:
        print(line, flush=True)
        if log:
            log.write(line + "\n")
            log.flush()

    return say
