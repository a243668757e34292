"""The loop's record is aggregated from per-step columns after the loop (issue 16, item 2):
row j is steps j k .. j k + k - 1, worst status, first non-zero reason, max of the rest."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from safeform.sim.loop import _rows_of_steps


def test_rows_aggregate_their_steps_and_a_short_last_row():
    ke, steps = 3, 8  # rows: steps 0-2, 3-5, 6-7
    status = np.array([0, 1, 0, 0, 0, 0, 2, 0, 9], dtype=np.int8)  # the 9th entry was never flown
    reason = np.array([0, 0, 0, 0, 4, 5, 0, 0, 7], dtype=np.int8)
    slack = np.array([0.0, 0.5, 0.1, 0, 0, 0, 0, 0.2, 99.0])
    active = np.array([1, 2, 3, 0, 0, 1, 0, 0, 99], dtype=np.int32)
    iters = np.array([0, 5, 0, 0, 0, 0, 3, 4, 99], dtype=np.int32)
    stime = np.array([1e-3, 0, 0, 0, 2e-3, 0, 0, 0, 9.0])
    interv = np.array([0.1, 0, 0, 0.3, 0, 0.2, 0, 0.05, 9.0])
    st, rs, sl, ac, it, tm, iv = _rows_of_steps(steps, ke, status, reason, slack, active, iters, stime, interv)
    assert st.tolist() == [1, 0, 2]
    assert rs.tolist() == [0, 4, 0]  # row 2 ends before the reason at step 8
    assert sl.tolist() == [0.5, 0.0, 0.2]
    assert ac.tolist() == [3, 1, 0] and it.tolist() == [5, 0, 4]
    assert tm.tolist() == [1e-3, 2e-3, 0.0] and iv.tolist() == [0.1, 0.3, 0.05]
    one = _rows_of_steps(steps, 1, status, reason, slack, active, iters, stime, np.zeros(0))
    assert one[0].tolist() == status[:steps].tolist() and one[1].tolist() == reason[:steps].tolist()
    assert one[-1] is None


def _rss_mib() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return float(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def _fresh_array(shape) -> np.ndarray:
    """An array on a fresh anonymous mapping (never touched: a long test process's heap may
    hand out pages that are resident already)."""
    import mmap

    buf = mmap.mmap(-1, int(np.prod(shape)) * 8)
    return np.frombuffer(buf, dtype=float).reshape(shape)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise is Linux's")
def test_record_pages_are_faulted_in_behind_the_loop_without_changing_what_it_wrote():
    import threading

    from safeform.sim.loop import _populate_behind, _record_array

    shape = (400, 1000, 3)  # 9.6 MB each, above HUGE_RECORD_BYTES
    written = _record_array(shape)
    written[:200] = np.arange(200)[:, None, None] + 0.5  # rows the loop has already written
    stop = threading.Event()
    t = _populate_behind([written], stop, chunk=1 << 20)
    assert t is not None
    written[200:] = -1.0  # the loop goes on writing while the pages are faulted in
    t.join(timeout=30)
    assert not t.is_alive()
    np.testing.assert_array_equal(written[:200], np.broadcast_to(np.arange(200)[:, None, None] + 0.5, (200, 1000, 3)))
    np.testing.assert_array_equal(written[200:], -1.0)
    # an untouched array becomes resident (unless the kernel refuses MADV_POPULATE_WRITE)
    fresh = _fresh_array(shape)
    before = _rss_mib()
    t = _populate_behind([fresh], stop)
    assert t is not None
    t.join(timeout=30)
    if tuple(int(x) for x in os.uname().release.split(".")[:2] if x.isdigit()) >= (5, 14):
        assert _rss_mib() - before > 0.9 * fresh.nbytes / 2**20
    # a set stop ends the walk before it starts: nothing more becomes resident
    stopped = threading.Event()
    stopped.set()
    late = _fresh_array(shape)
    before = _rss_mib()
    t = _populate_behind([late], stopped)
    assert t is not None
    t.join(timeout=30)
    assert _rss_mib() - before < 0.5 * late.nbytes / 2**20
    assert _populate_behind([np.empty(10)], stop) is None  # small arrays are left alone
