"""A command's stages: one progress bar over them and each stage's wall time.

Imports the standard library and ``tqdm`` only; :mod:`experiments.runs` loads it on first use
(``tqdm`` is not imported where a command only checks its folder).
"""

from __future__ import annotations

import contextlib
import time

from tqdm.auto import tqdm


class Stages:
    """A command's stages: a progress bar over them (``progress=False``: none) and each stage's
    wall time in :attr:`timings` (seconds, rounded to ``digits`` where given)."""

    def __init__(self, desc: str, total: int, *, progress: bool, leave: bool = True, digits: int | None = None):
        self.timings: dict[str, float] = {}
        self.digits = digits
        self.bar = tqdm(total=total, desc=desc, unit="stage", disable=not progress, leave=leave)

    @contextlib.contextmanager
    def stage(self, name: str):
        self.bar.set_postfix_str(name)
        t0 = time.perf_counter()
        yield
        dt = time.perf_counter() - t0
        self.timings[name] = dt if self.digits is None else round(dt, self.digits)
        self.bar.update()

    def close(self) -> None:
        self.bar.close()
