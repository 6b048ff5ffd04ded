"""Callbacks of a run: the CMA-ES progress line, the per-lap line and the closed loop's
checkpoint after every lap (the command line uses all three, the app the checkpoint)."""
from __future__ import annotations

import sys
import time

import numpy as np


class ProgressPrinter:
    """CMA-ES callback printing best lap time, penalty and generations per second to a stream
    (one line redrawn in place on a terminal, a line per block in a log file)."""

    def __init__(self, problem, cmap, total: int, stream=None, prefix: str = "optimize"):
        self.problem, self.cmap, self.total = problem, cmap, total
        self.stream, self.prefix = stream or sys.stderr, prefix
        self.t0 = time.perf_counter()
        self.first_block_s = None

    def __call__(self, progress) -> bool:
        from jaxrace.dense_check import dense_check

        g = int(progress.state.generation)
        if self.first_block_s is None:  # the first block includes compiling it
            self.first_block_s = time.perf_counter() - self.t0
        # the terms at the optimiser's samples from the dense check's program, which every
        # run compiles anyway (a program of their own cost a cold run 1.0-1.4 s)
        t = dense_check(self.problem, progress.best_x, self.cmap).terms
        rate = g / max(time.perf_counter() - self.t0, 1e-9)
        frac = min(g / max(self.total, 1), 1.0)
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        tty = getattr(self.stream, "isatty", lambda: False)()
        print(f"{chr(13) if tty else ''}{self.prefix} [{bar}] gen {g:5d}/{self.total}  "
              f"lap {t['T']:7.3f} s  penalty {t['cost'] - t['T']:8.2e}  {rate:6.1f} gen/s",
              end="" if tty else "\n", file=self.stream, flush=True)
        return False

    def close(self) -> None:
        if getattr(self.stream, "isatty", lambda: False)():
            print(file=self.stream, flush=True)


class LapPrinter:
    """Loop callback: one line per lap on stderr."""

    def __init__(self, stream=None):
        self.stream, self.t = stream or sys.stderr, time.perf_counter()

    def __call__(self, state, lap) -> bool:
        from jaxrace.loop import lap_line

        now = time.perf_counter()
        print(lap_line(lap, now - self.t), file=self.stream, flush=True)
        self.t = now
        return False


class LoopCheckpoint:
    """Loop callback: the whole loop state and the laps so far, after every lap
    (``jaxrace.checkpoint``: with the run's identity, the previous one kept)."""

    def __init__(self, path, identity: dict, static_lap_time: float, static_history, laps):
        self.path, self.identity, self.laps = path, identity, list(laps)
        self.static = {"static_lap_time": np.asarray(static_lap_time),
                       "static_history": np.asarray(static_history)}

    def __call__(self, state, lap) -> bool:
        from jaxrace import checkpoint
        from jaxrace.loop import state_arrays

        self.laps.append(lap)
        checkpoint.save(self.path, {**self.static, **state_arrays(state, self.laps)}, self.identity)
        return False
