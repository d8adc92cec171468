"""The ``plan`` learner's greedy policy remembers the plays of its episode: :class:`EpisodeMemory` keeps them and
:func:`correct_rollouts` corrects the learnt moves near where they were made (``PlanConfig.memory_radius_mm``).

Where the RBF units blur a field that turns within a unit's width, the learnt move there is wrong; the memory lets
the policy stop counting on it after a play or two instead of stalling.
"""

from __future__ import annotations

import numpy as np

__all__ = []


class EpisodeMemory:
    """The plays of the current episode (positions, notes, observed moves), which correct the learnt moves near
    where they were made (``PlanConfig.memory_radius_mm``). Episodes are told apart by :meth:`clear` (training)
    or by a position that the last play cannot have led to (greedy rollouts, whose resets the policy does not
    see)."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        """Forget the episode."""
        self._n = 0
        self._xy = np.empty((16, 2))
        self._note = np.empty(16, np.int64)
        self._move = np.empty((16, 2))
        self._last: tuple[np.ndarray, int, np.ndarray] | None = None

    def __len__(self) -> int:
        """Plays remembered (one per particle and play)."""
        return self._n

    def _append(self, xy_mm: np.ndarray, note: int, move_mm: np.ndarray) -> None:
        if self._n == len(self._note):          # grown by doubling: the arrays are read at every play
            self._xy = np.concatenate([self._xy, np.empty_like(self._xy)])
            self._note = np.concatenate([self._note, np.empty_like(self._note)])
            self._move = np.concatenate([self._move, np.empty_like(self._move)])
        self._xy[self._n] = xy_mm
        self._note[self._n] = note
        self._move[self._n] = move_mm
        self._n += 1

    def observe(self, xy_mm: np.ndarray, reset_mm: float) -> None:
        """The particles are now at ``xy_mm`` (P, 2): the outcome of the last play, remembered, or (if no play can
        have led there: the move differs from the expected one by more than ``reset_mm``) the start of a new
        episode."""
        if self._last is not None:
            last_xy, note, expected = self._last
            move = xy_mm - last_xy
            miss = np.sqrt(((move - expected) ** 2).sum(-1))                  # (P,) mm
            if miss.max() > reset_mm:
                self.clear()
                return
            for p in np.flatnonzero(~np.isnan(miss)):    # each particle's move is a sample of the note's field
                self._append(last_xy[p], note, move[p])

    def played(self, xy_mm: np.ndarray, note: int, expected_mm: np.ndarray) -> None:
        """Note ``note`` is played at ``xy_mm`` (P, 2), its expected moves ``expected_mm`` (P, 2) and their
        spread ``spread_mm`` (P, 2)."""
        self._last = (np.array(xy_mm, float), int(note), np.array(expected_mm, float))


def correct_rollouts(memories: list[EpisodeMemory], xy_mm: np.ndarray, move: np.ndarray, radius_mm: float,
                     prior_plays: float) -> np.ndarray:
    """The learnt moves corrected by the episodes' plays near where they were made, for m rollouts at once:
    rollout i's positions ``xy_mm[i]`` (P, 2) and learnt moves ``move[i P:(i + 1) P]`` (of (m P, A, 2)) by
    ``memories[i]``, ``(prior * m_a + sum_k w_k d_k) / (prior + sum_k w_k)`` over that memory's plays k of note a,
    ``w_k = exp(-|x - x_k|^2 / (2 radius^2))``; a rollout without plays keeps its moves. The numbers of one call
    per rollout, bit for bit (one bincount whose bins are the rollouts' positions and notes: each bin sums its
    rollout's plays in their order, as a bincount of that rollout alone does)."""
    m, p_count = xy_mm.shape[:2]
    n_notes = move.shape[1]
    sizes = np.array([len(memory) for memory in memories])
    if not sizes.any():
        return move
    # Pairs (position row q, entry e of q's rollout), row by row, each row's entries in their order.
    rows = np.repeat(np.arange(m * p_count), np.repeat(sizes, p_count))
    entries = [np.arange(n) for n in sizes]
    entry_xy = np.concatenate([memory._xy[:n] for memory, n in zip(memories, sizes, strict=True)])
    entry_note = np.concatenate([memory._note[:n] for memory, n in zip(memories, sizes, strict=True)])
    entry_move = np.concatenate([memory._move[:n] for memory, n in zip(memories, sizes, strict=True)])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    pick = np.concatenate([starts[i] + entries[i] for i in range(m) for _ in range(p_count)]).astype(np.intp)
    flat_xy = xy_mm.reshape(-1, 2)
    d2 = ((flat_xy[rows] - entry_xy[pick]) ** 2).sum(-1)
    k = np.exp(-0.5 * d2 / radius_mm ** 2)
    note = entry_note[pick]
    seen = entry_move[pick]
    base = rows * (3 * n_notes)
    bins = np.concatenate([base + note, base + n_notes + note, base + 2 * n_notes + note])
    sums = np.bincount(bins, np.concatenate([k, k * seen[:, 0], k * seen[:, 1]]),
                       3 * n_notes * m * p_count).reshape(m * p_count, 3, n_notes)
    weight = sums[:, 0]
    total = np.stack([sums[:, 1], sums[:, 2]], axis=-1)
    corrected = (prior_plays * move + total) / (prior_plays + weight)[..., None]
    # A rollout without plays keeps the learnt moves as they are (prior * m / prior need not round to m).
    empty = np.repeat(sizes == 0, p_count)
    corrected[empty] = move[empty]
    return corrected
