"""Moving a helper thread off a core (fgam.serve.affinity)."""

import os
import threading

import pytest

from fgam.attention import cpu_cores
from fgam.serve.affinity import CoreSteering

needs_two_cores = pytest.mark.skipif(
    not CoreSteering().enabled, reason="needs Linux and two physical cores or more"
)


def in_thread(fn):
    """What `fn()` returns, run on a new thread (affinity changes stay with that thread)."""
    out = {}
    thread = threading.Thread(target=lambda: out.setdefault("value", fn()))
    thread.start()
    thread.join()
    return out["value"]


def test_cpu_cores_cover_the_allowed_cpus():
    cores = cpu_cores()
    assert cores
    if hasattr(os, "sched_getaffinity"):
        assert set(cores) == os.sched_getaffinity(0)


@needs_two_cores
def test_move_off_leaves_that_cpus_core_and_only_the_calling_thread():
    steering = CoreSteering()
    cores = cpu_cores()
    before = os.sched_getaffinity(0)

    def move():
        cpu = steering.current_cpu()
        moved = steering.move_off(cpu)
        return cpu, moved, os.sched_getaffinity(0), steering.current_cpu()

    cpu, moved, allowed, now = in_thread(move)
    assert cpu in cores
    assert moved
    assert allowed and cores[cpu] not in {cores[c] for c in allowed}
    assert set(cores) - allowed == {c for c in cores if cores[c] == cores[cpu]}
    assert now in allowed
    assert os.sched_getaffinity(0) == before


def test_move_off_without_a_known_cpu_changes_nothing():
    steering = CoreSteering()

    def move():
        before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        results = (steering.move_off(None), steering.move_off(1 << 20))
        after = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        return results, before == after

    assert in_thread(move) == ((False, False), True)
