"""The loop's record is aggregated from per-step columns after the loop (issue 16, item 2):
row j is steps j k .. j k + k - 1, worst status, first non-zero reason, max of the rest."""

from __future__ import annotations

import numpy as np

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
