"""Graceful stops: SIGINT / SIGTERM become a flag the runners poll between blocks and laps,
so that a stopped run writes its checkpoint and the CLI exits with ``STOP_EXIT_CODE`` and
the command that resumes it (``resume_command``).
"""
from __future__ import annotations

import shlex
import signal
import threading
from typing import Any, Iterable

STOP_EXIT_CODE = 130
"""Exit code of a run stopped by Ctrl-C / SIGTERM after writing its checkpoint (128 + SIGINT)."""


class StopRequest:
    """SIGINT / SIGTERM -> a flag polled between blocks and laps (graceful stop).

    ``with StopRequest() as stop:`` installs handlers (main thread only; elsewhere it is a
    plain flag that :meth:`request` sets) and restores the previous ones on exit. The first
    signal sets :attr:`requested` (and :attr:`signal`); a second one raises
    KeyboardInterrupt at once. ``stop(progress)`` returns the flag, so the object is a
    CMA-ES callback that stops the run after the current block.
    """

    def __init__(self, signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM)):
        self.signals = tuple(signals)
        self.requested = False
        self.signal: int | None = None
        self.installed = False
        self._previous: dict[int, Any] = {}

    def request(self, signum: int | None = None) -> None:
        """Ask the run to stop (what the handlers do on the first signal)."""
        self.requested = True
        if self.signal is None:
            self.signal = signum

    def _handler(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}: stopping at once")
        self.request(signum)

    def __call__(self, *args, **kwargs) -> bool:
        return self.requested

    def __bool__(self) -> bool:
        return self.requested

    @property
    def signal_name(self) -> str | None:
        return signal.Signals(self.signal).name if self.signal is not None else None

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._previous[s] = signal.getsignal(s)
                signal.signal(s, self._handler)
            self.installed = True
        return self

    def __exit__(self, *exc) -> None:
        if self.installed:
            for s, h in self._previous.items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)
            self._previous.clear()
            self.installed = False


def resume_command(argv: list[str], prog: str = "jaxrace") -> str:
    """The command line that continues a stopped run: ``argv`` without ``--overwrite``, with
    ``--resume`` (shell-quoted), e.g. for "stopped; resume with: jaxrace optimize ... --resume"."""
    args = [a for a in argv if a != "--overwrite"]
    if "--resume" not in args:
        args.append("--resume")
    return " ".join(shlex.quote(a) for a in [prog, *args])
