"""lazy_kernels: a builder runs once, on first use, whatever the threads; a failed build is retried."""

import threading
import time

import numpy as np
import pytest

from scanrig.core import lazy_kernels


def test_builds_on_first_call_only_and_keeps_the_result():
    calls = []

    @lazy_kernels
    def kernels():
        """The builder's docstring."""
        calls.append(1)
        return object()

    assert calls == []  # decorating builds nothing
    first = kernels()
    assert kernels() is first and kernels() is first
    assert calls == [1]
    assert kernels.__name__ == "kernels" and kernels.__doc__ == "The builder's docstring."


def test_threads_arriving_together_build_once():
    calls = []
    start = threading.Barrier(8)

    @lazy_kernels
    def kernels():
        calls.append(1)
        time.sleep(0.05)  # a slow compile: the other threads arrive meanwhile
        return object()

    results = []

    def worker():
        start.wait()
        results.append(kernels())

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1
    assert len(results) == 8 and all(r is results[0] for r in results)


def test_a_failed_build_is_not_cached():
    attempts = []

    @lazy_kernels
    def kernels():
        attempts.append(1)
        if len(attempts) == 1:
            raise ImportError("no numba")
        return "built"

    with pytest.raises(ImportError):
        kernels()
    assert kernels() == "built" and kernels() == "built"
    assert len(attempts) == 2


def test_a_numba_kernel_through_the_getter():
    @lazy_kernels
    def kernels():
        import numba  # heavy: numba compiles on first use

        @numba.njit(nogil=True)
        def total(values):
            s = 0.0
            for v in values:
                s += v
            return s

        return total

    assert kernels()(np.arange(5.0)) == 10.0
