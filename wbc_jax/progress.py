"""Progress bars for long compiled loops, with the compilation time shown apart.

A compiled ``lax.scan`` gives no sign of life until it returns. :func:`scan_tick`, called in
a scan body, adds a host callback (``jax.debug.callback``) that advances the active
:class:`LoopProgress`; when no progress bar is active at trace time it adds nothing, so the
compiled program is unchanged. The bar is a ``tqdm`` bar on stderr; before the first tick
(i.e. while XLA compiles) it shows the elapsed compilation time, then the loop's own rate
and ETA. When stderr is not a terminal only the phase lines are printed ("compiling",
"compiled in X s", "ran N steps in Y s").

    with LoopProgress(total=cfg.n_control, desc="double support"):
        logs = compile_and_run(...)
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

_ACTIVE = None


def scan_tick(k) -> None:
    """Inside a scan body: advance the active progress bar by one step (``k`` is the step
    index; a negative one, the closed loop's initial evaluation, is not counted)."""
    bar = _ACTIVE
    if bar is None or not bar.ticks_enabled:
        return
    import jax

    jax.debug.callback(bar.tick, k)


class LoopProgress:
    """Context manager: a progress bar over ``total`` ticks of compiled loops.

    ``total``: the number of :func:`scan_tick` calls expected (control steps times the number
    of sequential chunks). ``enabled=None``: a live bar only when stderr is a terminal;
    ``enabled=False``: no bar and no host callback in the loop (only the start and end lines;
    the compile time is then not told apart).
    Attributes after the block: ``compile_s`` (start to first tick), ``run_s`` (first tick to
    the end), ``ticks``.
    """

    def __init__(self, total: int, desc: str = "", enabled: bool | None = None, stream=None, unit="step"):
        self.total, self.desc, self.unit = int(total), desc, unit
        self.stream = stream if stream is not None else sys.stderr
        self.live = (self.stream.isatty() if hasattr(self.stream, "isatty") else False) if enabled is None else enabled
        self.ticks_enabled = enabled is not False
        self.ticks = 0
        self.compile_s = None
        self.run_s = None
        self._t0 = self._t_first = None
        self._bar = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None

    # -- context ---------------------------------------------------------------------------------
    def __enter__(self):
        global _ACTIVE
        self._t0 = time.perf_counter()
        _ACTIVE = self
        if self.live:
            from tqdm import tqdm

            self._bar = tqdm(total=None, desc=f"{self.desc}: compiling", bar_format="{desc} {elapsed}",
                             file=self.stream, leave=False)
            self._thread = threading.Thread(target=self._spin, daemon=True)
            self._thread.start()
        else:
            print(f"{self.desc}: compiling ...", file=self.stream, flush=True)
        return self

    def __exit__(self, exc_type, exc, tb):
        global _ACTIVE
        _ACTIVE = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        end = time.perf_counter()
        with self._lock:
            if self._t_first is None:
                self.compile_s = end - self._t0
                self.run_s = 0.0
            else:
                self.run_s = end - self._t_first
            if self._bar is not None:
                self._bar.close()
        if exc_type is None and not self.ticks_enabled:
            print(f"{self.desc}: compiled and ran in {self.compile_s:.1f} s", file=self.stream, flush=True)
        elif exc_type is None:
            print(f"{self.desc}: compiled in {self.compile_s:.1f} s, ran {self.ticks} {self.unit}s in "
                  f"{self.run_s:.1f} s", file=self.stream, flush=True)
        return False

    # -- callbacks -------------------------------------------------------------------------------
    def _spin(self):
        while not self._stop.wait(0.5):
            with self._lock:
                if self._t_first is None and self._bar is not None:
                    self._bar.refresh()

    def tick(self, k=0, *_):
        if _ACTIVE is not self:  # a program traced under an earlier bar, run again later
            return
        if np.ndim(k) == 0 and int(k) < 0:  # before the first step: nothing to count
            return
        with self._lock:
            now = time.perf_counter()
            if self._t_first is None:
                self._t_first = now
                self.compile_s = now - self._t0
                if self.live:
                    from tqdm import tqdm

                    self._bar.close()
                    self._bar = tqdm(total=self.total, desc=f"{self.desc} (compiled in {self.compile_s:.1f} s)",
                                     unit=self.unit, file=self.stream, leave=False, mininterval=0.5)
                else:
                    print(f"{self.desc}: compiled in {self.compile_s:.1f} s, running {self.total} {self.unit}s",
                          file=self.stream, flush=True)
            self.ticks += 1
            if self._bar is not None and self._t_first is not None:
                self._bar.update(1)


class Phase:
    """Context manager for a step without ticks (loading, plotting, rendering): prints its
    name and, at the end, its duration (on stderr)."""

    def __init__(self, desc: str, stream=None):
        self.desc, self.stream = desc, stream if stream is not None else sys.stderr

    def __enter__(self):
        self._t0 = time.perf_counter()
        print(f"{self.desc} ...", file=self.stream, flush=True)
        return self

    def __exit__(self, exc_type, exc, tb):
        self.seconds = time.perf_counter() - self._t0
        if exc_type is None:
            print(f"{self.desc}: {self.seconds:.1f} s", file=self.stream, flush=True)
        return False
