"""Value iteration of the expected plays to a target on a lattice: the one Bellman solve that the DP controller
(:mod:`chladni_models.simulation.dp`, on a plate model) and the ``plan`` learner (:mod:`chladni_models.learning.plan`,
on what it has learnt) share.

Nothing here knows of plates or learners: the caller builds the transitions (one sparse row per lattice node and
note) and the cost of each play; :func:`solve_values` returns the values and the policy that achieves them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

__all__ = ["ValueSolution", "solve_values"]


class ValueSolution(NamedTuple):
    """What :func:`solve_values` found.

    Attributes
    ----------
    value : array (S,)
        Expected plays to the target from each node (0 on the target nodes).
    policy : int array (S,)
        The note of the last Bellman update at each node (-1 on the target nodes).
    updates : int
        Bellman updates made.
    residual : float
        Largest change of the last update, plays.
    """

    value: np.ndarray
    policy: np.ndarray
    updates: int
    residual: float


def solve_values(matrix: sp.csr_matrix, cost: np.ndarray, target: np.ndarray, value: np.ndarray | None = None, *,
                 tol: float, max_updates: int, sweeps: int, max_value: float = np.inf,
                 progress: bool = False, desc: str = "value iteration") -> ValueSolution:
    """Expected plays to the target on a lattice, by modified policy iteration from ``value``.

    ``V = min_a [cost_a + P_a V]`` with ``V = 0`` on the target nodes and ``V <= max_value`` (a finite cap keeps
    nodes without a way to the target finite). Each round is one Bellman update over every note, then ``sweeps``
    evaluations of the policy it chose; the iteration stops when no value changes by less than ``tol``. From
    ``V = 0`` the values increase monotonically to the fixed point.

    Parameters
    ----------
    matrix : csr matrix (A S, S)
        Row ``a S + s``: probabilities of the successors of playing note a at node s (rows may sum to less than 1:
        the rest is lost, its price is in ``cost``).
    cost : array (A, S)
        Cost of each play, plays.
    target : bool array (S,)
        Absorbing nodes with value 0.
    value : array (S,), optional
        Start of the iteration (a previous solve's values); zeros when not given.
    tol : float
        Stop when the Bellman update changes no value by more than this many plays.
    max_updates : int
        Bellman updates at most.
    sweeps : int
        Policy-evaluation sweeps between Bellman updates.
    max_value : float
        Cap of every value, plays (infinite: no cap).
    progress : bool
        Show a progress bar (stderr, TTY only) counting the updates and showing the residual.
    desc : str
        The bar's description.

    Returns
    -------
    ValueSolution
    """
    from chladni_models.core.progress import progress_bar

    a, s = cost.shape
    arange = np.arange(s)
    value = np.zeros(s) if value is None else np.minimum(np.where(target, 0.0, value), max_value)
    keep = sp.diags((~target).astype(float))
    policy = np.zeros(s, dtype=np.int64)
    residual, updates = np.inf, 0
    # No total: the cap is rarely reached (the residual falls below tol long before), so the bar counts Bellman
    # updates and shows the residual, the measure of how far the solve still has to go.
    bar = progress_bar(range(1, max_updates + 1), total=float("inf"), desc=desc, unit=" update", leave=False,
               disable=None if progress else True)
    for updates in bar:                                                      # noqa: B007 (returned)
        q = cost + (matrix @ value).reshape(a, s)
        policy = q.argmin(0)
        new = np.minimum(q[policy, arange], max_value)
        new[target] = 0.0
        residual = float(np.max(np.abs(new - value)))
        value = new
        bar.set_postfix_str(f"residual {residual:.3g} plays (stops below {tol:g})", refresh=False)
        if residual < tol:
            break
        p_pi = (keep @ matrix[policy * s + arange]).tocsr()
        c_pi = np.where(target, 0.0, cost[policy, arange])
        for _ in range(sweeps):
            value = np.minimum(c_pi + p_pi @ value, max_value)
    bar.close()
    return ValueSolution(value, np.where(target, -1, policy), updates, residual)
