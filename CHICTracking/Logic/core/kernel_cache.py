"""Whether numba is compiling the numeric kernels right now (DEVELOPERS.md, "Compiled kernels").

The kernels are ``numba.njit(cache=True)`` functions: a process loads them from numba's cache in
a fraction of a second, or, when the cache does not hold them (the first run on a machine, a new
Python or numba, changed code), compiles them, about 15 s on a 2-core machine. Building a
``Registrar`` and its ``warm_up`` are where that happens; a front end wraps them in
:func:`notify_first_compile` to tell its user why nothing happens for a while.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from numba.core import event

COMPILE_NOTICE = "compiling numeric kernels (first run on this machine, about 15 s)…"


class _FirstCompile(event.Listener):
    def __init__(self, callback: Callable[[], None]):
        self.callback = callback
        self.heard = False

    def on_start(self, ev) -> None:
        if not self.heard:
            self.heard = True
            self.callback()

    def on_end(self, ev) -> None:
        pass


@contextmanager
def notify_first_compile(callback: Callable[[], None]) -> Iterator[_FirstCompile]:
    """Within the block, ``callback()`` is called once, as numba starts compiling the first kernel
    its cache does not hold; never when every kernel comes from the cache. numba announces a
    compile (a cache miss) with its ``numba:compile`` event and a cache load with none. The yielded
    listener's ``heard`` says afterwards whether anything was compiled."""
    listener = _FirstCompile(callback)
    with event.install_listener("numba:compile", listener):
        yield listener
