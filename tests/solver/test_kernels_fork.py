"""The compiled scorer survives a fork and concurrent threads (solver/kernels.py, "Threading layer")."""
from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from solver.scoring import score_field
from tests.factories import affine_case


def _truth_and_field():
    from solver.scoring import CaseTruth

    c = affine_case(A=np.diag([0.03, -0.02, 0.015]), t=np.array([2.0, -1.0, 1.5]))
    t = CaseTruth(grid=c.grid, forward=c.forward, inverse=c.inverse, valid=c.valid,
                  reference_labels=c.reference_labels, deformed_labels=c.deformed_labels,
                  labels_table=c.labels_table)
    return t, 0.5 * t.inverse.astype(np.float64)


def _child(q):
    t, f = _truth_and_field()
    q.put(score_field(t, f, "inverse", kernels="numba")["domain"]["eps_abs"]["mean"])


def test_a_forked_child_scores_after_the_parent_ran_the_kernels():
    t, f = _truth_and_field()
    parent = score_field(t, f, "inverse", kernels="numba")["domain"]["eps_abs"]["mean"]
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(q,))
    p.start()
    p.join(120)
    assert p.exitcode == 0  # GNU OpenMP's layer terminated the child here
    assert q.get(timeout=5) == parent


def test_threads_scoring_at_once_get_the_serial_result():
    t, f = _truth_and_field()
    want = score_field(t, f, "inverse", kernels="numba")
    with ThreadPoolExecutor(4) as ex:
        got = list(ex.map(lambda _: score_field(t, f, "inverse", kernels="numba"), range(8)))
    assert all(g["domain"]["eps_abs"]["mean"] == want["domain"]["eps_abs"]["mean"] for g in got)
