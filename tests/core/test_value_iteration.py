"""The value iteration the DP controller and the ``plan`` learner share (chladni_models.core.value_iteration)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from chladni_models.core.value_iteration import solve_values


def test_solve_values_gives_the_expected_plays_of_a_chain():
    # Nodes 0..9 on a line, target node 9; note 0 moves one node right with probability 0.5 (else stays), note 1
    # does not move: the expected plays from node i are 2 (9 - i).
    s = 10
    rows, cols, vals = [], [], []
    for i in range(s):
        rows += [i, i, s + i]
        cols += [min(i + 1, s - 1), i, i]
        vals += [0.5, 0.5, 1.0]
    matrix = sp.csr_matrix((vals, (rows, cols)), shape=(2 * s, s))
    target = np.arange(s) == s - 1
    value, policy, updates, residual = solve_values(matrix, np.ones((2, s)), target, np.zeros(s), tol=1e-9,
                                                    max_updates=500, sweeps=30, max_value=1e6)
    np.testing.assert_allclose(value, 2.0 * (s - 1 - np.arange(s)), atol=1e-6)
    assert residual < 1e-9 and updates > 1
    # Moving right is the policy everywhere but on the target (-1).
    assert policy.tolist() == [0] * (s - 1) + [-1]
    # The cap bounds nodes from which the target cannot be reached (here: note 0 never moves).
    stuck = sp.csr_matrix((np.ones(2 * s), (np.arange(2 * s), np.tile(np.arange(s), 2))), shape=(2 * s, s))
    value = solve_values(stuck, np.ones((2, s)), target, tol=1e-9, max_updates=500, sweeps=30, max_value=40.0).value
    assert value[-1] == 0 and np.all(value[:-1] == 40.0)




def test_a_warm_start_gives_the_same_values_in_fewer_updates():
    s = 30
    rows, cols, vals = [], [], []
    for i in range(s):
        rows += [i, i, s + i]
        cols += [min(i + 1, s - 1), i, max(i - 1, 0)]
        vals += [0.6, 0.4, 1.0]
    matrix = sp.csr_matrix((vals, (rows, cols)), shape=(2 * s, s))
    target = np.arange(s) == s - 1
    cold = solve_values(matrix, np.ones((2, s)), target, tol=1e-10, max_updates=500, sweeps=5)
    warm = solve_values(matrix, np.ones((2, s)), target, cold.value, tol=1e-10, max_updates=500, sweeps=5)
    np.testing.assert_allclose(warm.value, cold.value, atol=1e-8)
    assert warm.updates < cold.updates and warm.value[-1] == 0.0
