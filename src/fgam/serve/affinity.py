"""Keep a helper thread off the core of the thread that hands it work (Linux).

A thread woken by another is often placed by Linux's scheduler on the waker's CPU, even
with another core idle, and the two then take turns on one core. The server hashes each
image on a helper thread beside the worker that localizes it, so that the hash costs no
time; placed on the worker's core, it costs its whole time. On this project's 2-core AMD
EPYC, ``benchmarks/load_serve.py`` found the server's ``localize`` of a BMP 1.1 to 1.2 ms
slower than its own, and 0.0 to 0.3 ms slower once the helper moved itself off that core
before it hashed, as it now does.

Where the calling thread's CPU or the affinity calls are not available (not Linux, or one
core), nothing is moved.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable

from fgam.attention import cpu_cores

__all__ = ["CoreSteering"]


def _sched_getcpu() -> Callable[[], int] | None:
    """The C library's ``sched_getcpu`` (the calling thread's CPU), or None without one."""
    try:
        fn = ctypes.CDLL(None).sched_getcpu
    except (OSError, AttributeError, TypeError):
        return None
    fn.argtypes = []
    fn.restype = ctypes.c_int
    return fn


class CoreSteering:
    """Which CPU a thread runs on, and moving a thread off that CPU's physical core.

    The CPUs are those this process may run on when the object is made; SMT siblings count
    as one core (:func:`fgam.attention.cpu_cores`).
    """

    def __init__(self) -> None:
        cores = cpu_cores()
        self._elsewhere = {
            cpu: frozenset(other for other, core in cores.items() if core != key)
            for cpu, key in cores.items()
        }
        usable = hasattr(os, "sched_setaffinity") and len(set(cores.values())) > 1
        self._getcpu = _sched_getcpu() if usable else None

    @property
    def enabled(self) -> bool:
        """True where threads can be moved (Linux, more than one physical core)."""
        return self._getcpu is not None

    def current_cpu(self) -> int | None:
        """The CPU the calling thread runs on now (None where unknown)."""
        if self._getcpu is None:
            return None
        cpu = self._getcpu()
        return cpu if cpu >= 0 else None

    def move_off(self, cpu: int | None) -> bool:
        """Let the calling thread run only on the physical cores other than `cpu`'s.

        Returns False, and changes nothing, where `cpu` is None or unknown, no other core is
        allowed, or the system refuses.
        """
        elsewhere = self._elsewhere.get(cpu) if cpu is not None else None
        if not elsewhere or self._getcpu is None:
            return False
        try:
            os.sched_setaffinity(0, elsewhere)
        except OSError:
            return False
        return True
