"""``plan``: a learner that plans over what it has learnt: value iteration on the learnt mean move and spread of
every note, with optimism where the data are thin driving the exploration.

Still model-free in the paper's sense: it sees only the environment's transitions (positions before and after
each play, the episode ends) and the task (targets, tolerance, nominal start), never a plate model. From the
transitions it learns, per note, on the normalised RBF features of the ``nfq`` learner (:class:`~.nfq.RBFNetwork`,
ridge regression with Woodbury updates): the mean move ``m_a(s)``, the mean squared move (hence the spread
``sigma_a(s)``), the risk of losing the particle, and a soft count ``n_a(s)`` of the plays made near ``s``. On a
lattice over the manipulation box it then solves, per particle, the expected number of plays to the target

``V(s) = min_a [1 + L r_a(s) + E V(s + m_a(s) + e)],  e ~ N(0, diag(sigma_a(s)^2))``,

by modified policy iteration (the Bellman equation of the DP controller, on the learnt statistics instead of a
model). Plays choose the note of least ``1 + L r_a + E V(next)`` at the particle's exact position (one play of
lookahead on the plan); for several particles the particles' values are summed (or their squares: far particles
weigh more and an arrived one is held).

Exploration is mostly optimism in the face of uncertainty: while training, a note played fewer than about
``prior_plays`` times near ``s`` is assumed to move the particle up to ``optimism_mm`` further along the plan's
way to the target (``optimism_mm * prior / (prior + n_a(s))``), in the training plan's value iteration as well as
in the choice of the play, so the plays concentrate around the route and the start rather than covering the box.
Random notes (``epsilon``, after ``epsilon_from_episode`` episodes) also try the notes that move the particle
elsewhere. The evaluated (greedy) policy plans on the learnt statistics alone, corrected near where its episode
has played by what those plays did (``memory_radius_mm``, :mod:`.plan_memory`). Training episodes can also first
steer back to the nominal start (``start_fraction``), so that the route from the evaluation start is what gets
explored, and some play the greedy policy (``greedy_fraction``), so that its mistakes become data where they
matter.

Read top to bottom: :class:`PlanConfig`, :class:`MoveStatistics` (the regression), :class:`PlanLearner`
(planning, acting, learning, persistence); the lattice is :mod:`.lattice`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
import torch

from chladni_models.core.errors import InvalidParameterError
from chladni_models.core.task import Task, ended_lost, reached
from chladni_models.core.value_iteration import ValueSolution, solve_values
from chladni_models.learning.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    PROBABILITY,
    CheckedConfig,
    TrainingStateError,
    Transitions,
    array_like,
    check_training_state,
    generator_state,
    set_generator_state,
    task_goals,
    to_tensor,
)
from chladni_models.learning.lattice import Lattice, sigma_coordinates
from chladni_models.learning.nfq import RBFConfig, RBFNetwork
from chladni_models.learning.plan_memory import EpisodeMemory, correct_rollouts

__all__ = ["MoveStatistics", "PlanConfig", "PlanLearner"]

logger = logging.getLogger(__name__)

#: Planning lattice nodes at most (a node holds every note's statistics and transitions: 100,000 are about a GB).
MAX_LATTICE_NODES = 100_000


@dataclass(frozen=True)
class PlanConfig(CheckedConfig):
    """Hyper-parameters of the planning learner (``--algo plan``); see docs/learning.md for the measurements."""

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        "rbf_spacing_mm": POSITIVE, "rbf_width_mm": POSITIVE, "rbf_margin_mm": NON_NEGATIVE, "rbf_ridge": POSITIVE,
        "lattice_mm": POSITIVE, "loss_plays": NON_NEGATIVE, "wall_plays_per_mm": NON_NEGATIVE,
        "max_value_plays": POSITIVE, "optimism_mm": NON_NEGATIVE, "prior_plays": POSITIVE,
        "greedy_prior_plays": NON_NEGATIVE, "epsilon": PROBABILITY,
        "epsilon_from_episode": NON_NEGATIVE, "start_fraction": PROBABILITY, "greedy_fraction": PROBABILITY,
        "greedy_from_episode": NON_NEGATIVE, "memory_radius_mm": NON_NEGATIVE, "memory_prior_plays": POSITIVE,
        "memory_reset_mm": POSITIVE, "start_plays": NON_NEGATIVE, "start_radius_mm": POSITIVE,
        "plan_dense_episodes": NON_NEGATIVE, "plan_every": AT_LEAST_ONE, "plan_fraction": NON_NEGATIVE,
        "combine": ("summed", "squared"), "plan_tol": POSITIVE, "plan_max_updates": AT_LEAST_ONE,
        "plan_sweeps": NON_NEGATIVE}

    #: Spacing of the RBF centres, mm (a grid over the box around every start and target plus ``rbf_margin_mm``).
    rbf_spacing_mm: float = 2.0
    #: Width (standard deviation) of the RBF units, mm.
    rbf_width_mm: float = 1.5
    #: Margin around the box spanned by start and target covered by RBF centres and by the planning lattice, mm.
    rbf_margin_mm: float = 8.0
    #: Ridge penalty of the RBF output weights (pulls the statistics of rarely tried notes towards 0).
    rbf_ridge: float = 0.02
    #: Spacing of the planning lattice, mm.
    lattice_mm: float = 0.75
    #: Cost of losing a particle (off the plate), plays, times the learnt risk of the play.
    loss_plays: float = 300.0
    #: Cost of a play that ends beyond the box the learner plans in, plays per mm beyond it: a soft wall (values
    #: outside would be extrapolations), which also steers a particle that noise pushed out back in.
    wall_plays_per_mm: float = 50.0
    #: Value of a lattice node from which the plan finds no way to the target, plays (a cap: keeps the value
    #: iteration finite where nothing is known).
    max_value_plays: float = 400.0
    #: Optimism while training: the extra move, mm, towards the target (along the plan) that a note never played
    #: near the particle might make; it shrinks as ``prior_plays / (prior_plays + n)`` after n plays nearby.
    optimism_mm: float = 0.15
    #: Soft count of plays near a position at which a note's optimism is halved.
    prior_plays: float = 2.0
    #: Pessimism of the greedy (evaluated) policy: a note's learnt move counts ``n / (n + greedy_prior_plays)``
    #: after a soft count of n plays nearby, so the plan keeps to where it has seen the notes work (0 = off).
    greedy_prior_plays: float = 1.0
    #: Probability of a uniformly random note in a training play (see ``epsilon_from_episode``; 0 = none). The
    #: optimism only proposes notes that might move the particle towards the target; random notes also try
    #: those that move it elsewhere, where the learnt route stalls or a shorter one begins (docs/learning.md).
    epsilon: float = 0.2
    #: Random notes (``epsilon``) only in the episodes after this many: before, the plays are better spent on
    #: the route the optimism finds.
    epsilon_from_episode: int = 20
    #: Probability that a training episode first steers back to the nominal start (an optimistic plan to it) before it
    #: plans towards the target: the route from the evaluation start is what gets explored.
    start_fraction: float = 0.5
    #: Probability that a training episode plays the greedy (evaluated) policy, after its way back to the start
    #: if it has one, instead of the optimistic one: where the learnt moves the greedy plan counts on are wrong,
    #: its plays there become data (0 = never).
    greedy_fraction: float = 0.25
    #: Greedy training episodes only from this episode on: before, the plan knows too little for its route to be
    #: worth the plays, and optimism explores instead.
    greedy_from_episode: int = 20
    #: The greedy policy remembers the plays of its episode and corrects the learnt moves by them near where they
    #: were made: note a's move at s becomes ``(memory_prior_plays m_a(s) + sum_j k_j d_j) / (memory_prior_plays
    #: + sum_j k_j)`` over the episode's plays j of a, moves d_j observed at s_j, ``k_j = exp(-|s - s_j|^2 / 2
    #: r^2)``, r = ``memory_radius_mm``: where the learnt move is wrong (a field that turns within a unit's
    #: width) the policy stops counting on it after a play or two instead of stalling (0 = no memory).
    memory_radius_mm: float = 1.0
    #: Weight of the learnt move against the episode's plays, plays (see ``memory_radius_mm``).
    memory_prior_plays: float = 1.0
    #: A position that differs from the last one plus the move expected of the last note by more than this, mm,
    #: starts a new episode for the memory (a reset: the policy is not told of them).
    memory_reset_mm: float = 2.0
    #: Plays at most of the way back to the nominal start (the episode then plans towards the target).
    start_plays: int = 40
    #: Distance to the nominal start at which the way back ends, mm.
    start_radius_mm: float = 2.0
    #: Re-plan after every one of the first this many episodes ...
    plan_dense_episodes: int = 20
    #: ... and later after every this many episodes or ``plan_fraction`` of the episodes so far, whichever is more
    #: (the learnt statistics themselves update after every episode; the plans cost most of the training time).
    plan_every: int = 5
    #: See ``plan_every``: 0.1 re-plans after episodes 1-20, 25, 30, ..., 50, 56, 63, 70, 78, ...
    plan_fraction: float = 0.1
    #: Several particles: the plays still to go of the particles are "summed" or their squares ("squared":
    #: far particles weigh more, an arrived particle is held still).
    combine: str = "squared"
    #: Stop the value iteration when no value changes by more than this, plays.
    plan_tol: float = 0.01
    #: Bellman updates per plan at most.
    plan_max_updates: int = 200
    #: Policy-evaluation sweeps between Bellman updates (modified policy iteration).
    plan_sweeps: int = 30


class MoveStatistics(RBFNetwork):
    """The ``nfq`` RBF regression with two more outputs per note, the squared move along x and y (mm^2), and a
    soft count of the plays of every note near every unit.

    Outputs per note: move x, move y (mm), loss indicator, move x^2, move y^2 (mm^2). The spread of a note's
    move at ``s`` is ``sqrt(max(E[d^2] - E[d]^2, 0))`` per axis. ``counts[a]`` sums the normalised unit responses
    of the plays of note a, so ``phi(s) . counts[a] / phi(s) . phi(s)`` is about the number of plays of a within
    a unit's width of ``s``.
    """

    n_outputs: ClassVar[int] = 5

    def __init__(self, task: Task, n_notes: int, config: PlanConfig) -> None:
        super().__init__(task, n_notes, RBFConfig(rbf_spacing_mm=config.rbf_spacing_mm,
                                                  rbf_width_mm=config.rbf_width_mm,
                                                  rbf_margin_mm=config.rbf_margin_mm, rbf_ridge=config.rbf_ridge,
                                                  objective="progress"))
        self.counts = np.zeros((n_notes, self.n_features))
        self._centre_x, self._centre_y = self.centres[:, 0].copy(), self.centres[:, 1].copy()

    def features(self, xy_mm: np.ndarray) -> np.ndarray:
        """:meth:`RBFNetwork.features` (the same numbers) in fewer numpy calls: a play's lookahead computes them
        at one position, where numpy's per-call overhead is most of the cost."""
        xy = np.asarray(xy_mm, float).reshape(-1, 2)
        dx = xy[:, 0:1] - self._centre_x
        dy = xy[:, 1:2] - self._centre_y
        logits = -0.5 * (dx * dx + dy * dy) / self.width ** 2
        logits -= logits.max(axis=1, keepdims=True)
        phi = np.exp(logits)
        phi /= phi.sum(axis=1, keepdims=True)
        return phi

    def _regressands(self, move_mm: np.ndarray, lost_share: np.ndarray) -> np.ndarray:
        return np.concatenate([move_mm, lost_share[:, None], move_mm ** 2], axis=1)

    def add(self, xy_mm: np.ndarray, action: np.ndarray, next_xy_mm: np.ndarray,
            lost: np.ndarray | None = None) -> None:
        """Add transitions as :meth:`RBFNetwork.add` does, and count them."""
        super().add(xy_mm, action, next_xy_mm, lost)
        xy_mm = np.asarray(xy_mm, float)
        phi = self.features(xy_mm)                                             # (n P, F)
        note = np.repeat(np.asarray(action, np.int64), xy_mm.shape[1])
        np.add.at(self.counts, note, phi)

    def statistics(self, xy_mm: np.ndarray, groups: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                     np.ndarray]:
        """Learnt statistics of every note at positions (..., 2) mm, flattened to m positions.

        ``groups`` > 1 splits the m positions into that many equal groups whose products are computed apart (one
        stacked matrix product): the numbers of separate calls, one per group, bit for bit (a product over more
        rows need not round as one over fewer does). The rollouts of a batched evaluation use it.

        Returns
        -------
        move : array (m, A, 2)
            Mean move, mm.
        spread : array (m, A, 2)
            Standard deviation of the move per axis, mm.
        risk : array (m, A)
            Probability that the play loses the particle, in [0, 1].
        plays : array (m, A)
            Soft count of the note's plays near the position.
        """
        xy = np.asarray(xy_mm, float).reshape(-1, 2)
        phi = self.features(xy)                                                # (m, F)
        grouped = phi if groups == 1 else phi.reshape(groups, -1, phi.shape[1])
        out = (grouped @ self._flat).reshape(len(xy), self.n_notes, self.n_outputs)
        move = out[..., :2]
        spread = np.sqrt(np.maximum(out[..., 3:5] - move ** 2, 0.0))
        risk = np.minimum(np.maximum(out[..., 2], 0.0), 1.0)                  # np.clip's numbers, faster
        plays = (grouped @ self.counts.T).reshape(len(xy), self.n_notes) / (phi * phi).sum(axis=1, keepdims=True)
        return move, spread, risk, plays


class PlanLearner:
    """The ``plan`` learner: one play of lookahead on value iteration over the learnt statistics.

    Parameters
    ----------
    task : Task
        Targets, tolerance, plate size and nominal start (the RBF centres and the lattice cover the box around
        start and target).
    n_notes : int
        Number of notes A.
    config : PlanConfig
    seed : int
        Seeds every draw of the learner (one numpy Generator: ties, random notes, returns to the start).
    """

    algo: ClassVar[str] = "plan"

    def __init__(self, task: Task, n_notes: int, config: PlanConfig, seed: int) -> None:
        self.task, self.n_notes, self.config = task, n_notes, config
        self.rng = np.random.default_rng(seed)
        self.stats = MoveStatistics(task, n_notes, config)
        self.data = Transitions.empty(task.n_particles)
        self.episode = 0
        lo, hi = task.box(config.rbf_margin_mm)
        lo, hi = lo.min(axis=0), hi.max(axis=0)
        ny, nx = Lattice.grid_shape(lo, hi, config.lattice_mm)
        if ny * nx > MAX_LATTICE_NODES:  # each node holds every note's statistics and transitions: kB a node
            raise InvalidParameterError("lattice_mm", f"{config.lattice_mm:g} over the {hi[0] - lo[0]:g} x "
                                                      f"{hi[1] - lo[1]:g} mm box gives {ny * nx:,} lattice nodes (at "
                                                      f"most {MAX_LATTICE_NODES:,}): a larger lattice_mm or a smaller "
                                                      f"rbf_margin_mm")
        self.lattice = Lattice(lo, hi, config.lattice_mm)
        self.targets = np.asarray(task.target_mm, float).reshape(-1, 2)
        self.start = None if task.start_mm is None else np.asarray(task.start_mm, float).reshape(-1, 2)
        dist = np.linalg.norm(self.lattice.nodes[None] - self.targets[:, None], axis=-1)       # (P, S)
        self._target_nodes = dist <= task.tolerance_mm
        # Before any data every note is assumed to make the optimistic move straight to the target.
        self.values_explore = np.where(self._target_nodes, 0.0,
                                       np.maximum(dist - task.tolerance_mm, 0.0) / max(config.optimism_mm, 1e-3))
        self.values_greedy = np.zeros_like(dist)
        # The optimistic plan of the way back to the nominal start (the target's when there is no start).
        home = self.targets if self.start is None else self.start
        dist = np.linalg.norm(self.lattice.nodes[None] - home[:, None], axis=-1)
        self._start_nodes = dist <= config.start_radius_mm
        self.values_start = np.where(self._start_nodes, 0.0,
                                     np.maximum(dist - config.start_radius_mm, 0.0) / max(config.optimism_mm, 1e-3))
        self._update_gradients()
        self._returning = False                      # the episode is on its way back to the nominal start
        self._return_left = 0
        self._greedy_episode = False                 # the episode plays the greedy policy (``greedy_fraction``)
        # The greedy policy's memory of its episode (``memory_radius_mm``): one for the training episodes (told
        # apart by add_episode) and one for the greedy rollouts, which must not leak into the training.
        self._memory = {True: EpisodeMemory(), False: EpisodeMemory()}
        self._rollout_memories: dict[int, EpisodeMemory] = {}   # those of act_rollouts, per rollout
        self._plans = 0
        self._planned_at = 0                         # the episode after which the plans were last made

    # -- planning
    def _transitions(self, node_stats: tuple[np.ndarray, ...], grad: np.ndarray | None, target: np.ndarray,
                     optimism_mm: float, particle: int = 0) -> tuple[sp.csr_matrix, np.ndarray]:
        """The lattice's transition matrix (A S, S) and costs (A, S) from the learnt statistics at the nodes
        (``MoveStatistics.statistics``); with optimism, every note's move gains ``optimism_mm * u`` along the
        plan's descent (``grad``, the gradient (S, 2) of its values, towards the target); without, the moves
        are those the greedy plan of ``particle`` counts on."""
        lat, c = self.lattice, self.config
        move, spread, risk, plays = node_stats                                  # (S, A, 2) ...
        if optimism_mm > 0:
            mean = lat.nodes[:, None] + move
        else:
            mean = lat.nodes[:, None] + self._trusted(lat.nodes, move, spread, plays, particle)
        if optimism_mm > 0:
            mean = mean + self._optimistic_shift(lat.nodes, grad, target, plays, optimism_mm)
        s, a = mean.shape[:2]
        mean = mean.transpose(1, 0, 2)                                         # (A, S, 2): rows a S + s
        points = mean[..., None, :]                                             # (A, S, 1, 2)
        idx, w = lat.weights(points)                                            # (A, S, 1, 4)
        k = w.shape[-1] * w.shape[-2]
        # Duplicate entries (successors clipped onto an edge) add up in products: no need to sum them first.
        matrix = sp.csr_matrix((w.ravel(), idx.ravel(), np.arange(0, k * a * s + 1, k)), shape=(a * s, s))
        # A play that ends beyond the box lands on its edge and pays for the distance (the soft wall).
        beyond = lat.outside_mm(points).mean(-1)                               # (A, S)
        cost = 1.0 + c.loss_plays * risk.T + c.wall_plays_per_mm * beyond       # (A, S)
        return matrix, cost

    def _trusted(self, xy_mm: np.ndarray, move: np.ndarray, spread: np.ndarray, plays: np.ndarray,
                 particle: int) -> np.ndarray:
        """The moves (m, A, 2) at positions (m, 2) that the greedy plan of ``particle`` counts on: in the box,
        shrunk where seldom seen (``greedy_prior_plays``)."""
        c = self.config
        # Beyond the box (pushed out by noise) the moves are trusted as extrapolated: the way back is all that
        # matters there, and what was seldom seen is all there is.
        trusted = move
        if c.greedy_prior_plays > 0:
            trusted = trusted * (plays / (plays + c.greedy_prior_plays))[..., None]
        beyond = xy_mm - np.minimum(np.maximum(xy_mm, self.lattice.lo), self.lattice.hi)
        if not beyond.any():                                                    # (the usual case: all inside)
            return trusted
        return np.where(self.lattice.inside(xy_mm)[:, None, None], trusted, move)

    def _descent(self, xy_mm: np.ndarray, grad: np.ndarray | None, target_mm: np.ndarray) -> np.ndarray:
        """Unit vectors (m, 2) down a plan's gradient ``grad`` (S, 2) at positions (m, 2), straight to the target
        where the plan is flat (or without a plan)."""
        direction = np.asarray(target_mm, float).reshape(1, 2) - xy_mm
        if grad is not None:
            down = -self._gradient_at(grad, xy_mm)
            direction = np.where((np.sqrt((down * down).sum(1)) > 1e-6)[:, None], down, direction)
        norm = np.sqrt((direction * direction).sum(1, keepdims=True))
        return np.divide(direction, norm, out=np.zeros_like(direction), where=norm > 0)

    def _optimistic_shift(self, xy_mm: np.ndarray, grad: np.ndarray | None, target_mm: np.ndarray,
                          plays: np.ndarray, optimism_mm: float) -> np.ndarray:
        """Optimistic extra move (m, A, 2) at positions (m, 2): ``optimism * u`` down the plan's gradient ``grad``
        (S, 2) (straight to the target where the plan is flat), ``u = prior / (prior + plays)``."""
        u = self.config.prior_plays / (self.config.prior_plays + plays)                       # (m, A)
        return optimism_mm * u[..., None] * self._descent(xy_mm, grad, target_mm)[:, None, :]

    def _gradient_at(self, grad: np.ndarray, xy_mm: np.ndarray) -> np.ndarray:
        """A lattice gradient (S, 2) interpolated at positions (m, 2): (m, 2) per mm."""
        idx, w = self.lattice.weights(xy_mm)
        return (grad[idx] * w[..., None]).sum(-2)

    def plan(self) -> None:
        """Re-solve both plans: the optimistic one of the training plays (from its last values) and the greedy
        one on the learnt statistics alone (from its last values)."""
        c = self.config
        node_stats = self.stats.statistics(self.lattice.nodes)
        for p, target in enumerate(self.targets):
            shared, cost = self._transitions(node_stats, None, target, 0.0, p)
            greedy = self._solve(shared, cost, self._target_nodes[p], self.values_greedy[p])
            self.values_greedy[p] = greedy.value
            matrix, cost_o = self._transitions(node_stats, self._grad_explore[p], target, c.optimism_mm)
            explore = self._solve(matrix, cost_o, self._target_nodes[p], self.values_explore[p])
            self.values_explore[p] = explore.value
            logger.debug("plan after episode %d, particle %d: %d greedy and %d optimistic updates", self.episode, p,
                         greedy.updates, explore.updates)
            if self.start is not None and c.start_fraction > 0:
                matrix, cost_o = self._transitions(node_stats, self._grad_start[p], self.start[p], c.optimism_mm)
                self.values_start[p] = self._solve(matrix, cost_o, self._start_nodes[p], self.values_start[p]).value
        self._plans += 1
        self._planned_at = self.episode
        self._update_gradients()

    def _solve(self, matrix: sp.csr_matrix, cost: np.ndarray, target: np.ndarray, value: np.ndarray
               ) -> ValueSolution:
        """One plan's value iteration from its last values, with the configuration's tolerance and caps."""
        c = self.config
        return solve_values(matrix, cost, target, value, tol=c.plan_tol, max_updates=c.plan_max_updates,
                            sweeps=c.plan_sweeps, max_value=c.max_value_plays)

    def _update_gradients(self) -> None:
        """What acting reads from the plans, derived from their values whenever they change: the gradients
        (P, S, 2), the direction of the optimism, and the cell tables (P, 4, S) of :meth:`Lattice.walled_values`
        (a play's lookahead interpolates the plan at 4 A points: gathered once per plan, not per play)."""
        lat = self.lattice
        self._grad_explore = np.stack([lat.gradient(v) for v in self.values_explore])
        self._grad_start = np.stack([lat.gradient(v) for v in self.values_start])
        self._grad_greedy = np.stack([lat.gradient(v) for v in self.values_greedy])
        # Per plan, its gradients and its goals: the direction of its optimism (straight to the goals where flat).
        self._directions = {"greedy": (self._grad_greedy, self.targets), "explore": (self._grad_explore, self.targets),
                            "start": (self._grad_start, self.start)}
        self._corners = {name: np.stack([lat.corners(v) for v in values]) for name, values in
                         (("greedy", self.values_greedy), ("explore", self.values_explore),
                          ("start", self.values_start))}

    # -- acting
    def _expected_costs(self, xy_mm: np.ndarray, plan: str,
                        stats: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
        """Cost of every note at the states (n, P, 2) mm: the loss risk plus the combined expected plays still to
        go after the play, (n, A), on the plan ``plan``: "greedy" (the learnt statistics alone), "explore" (the
        optimistic plan towards the targets) or "start" (the optimistic way back to the nominal start); the
        optimistic ones add ``optimism_mm`` along their plan's gradient (straight to its goals where it is
        flat). ``stats``: the learnt statistics at the states (``MoveStatistics.statistics``), if known."""
        c = self.config
        corners = self._corners[plan]
        optimism_mm = 0.0 if plan == "greedy" else c.optimism_mm
        grads, goals = self._directions[plan]
        n, p_count = xy_mm.shape[:2]
        move, spread, risk, plays = self.stats.statistics(xy_mm) if stats is None else stats   # (n P, A, 2), ...
        shape = (n, p_count, self.n_notes)
        move, spread = move.reshape(*shape, 2), spread.reshape(*shape, 2)
        plays = plays.reshape(shape)
        total = np.zeros((n, self.n_notes))
        for p in range(p_count):
            if optimism_mm > 0:
                mean = xy_mm[:, p, None] + move[:, p]                          # (n, A, 2)
            else:
                mean = xy_mm[:, p, None] + self._trusted(xy_mm[:, p], move[:, p], spread[:, p], plays[:, p], p)
            if optimism_mm > 0:
                mean = mean + self._optimistic_shift(xy_mm[:, p], grads[p], goals[p], plays[:, p], optimism_mm)
            points = sigma_coordinates(mean, spread[:, p])                     # (2, 4, n, A)
            walled = self.lattice.walled_values(corners[p], points, c.wall_plays_per_mm)           # (4, n, A)
            after = (walled[0] + walled[1] + walled[2] + walled[3]) / 4          # the mean, in numpy's order
            total += after ** 2 if c.combine == "squared" and p_count > 1 else after
        return total + c.loss_plays * risk.reshape(shape).sum(1)

    def q_values(self, xy_mm: np.ndarray, goal_mm: np.ndarray | None = None) -> np.ndarray:
        """Q of every note at positions (n, P, 2) mm: minus the greedy plan's expected plays to go after the play
        (the loss risk included; for several particles their combination), (n, A). For goals other than the
        task's targets (the plan is made for those), the learnt moves projected on the unit vectors to the goals."""
        xy_mm = np.asarray(xy_mm, float)
        if goal_mm is not None and not np.array_equal(np.asarray(goal_mm, float), task_goals(self.task, xy_mm)):
            return self.stats.q(xy_mm, np.asarray(goal_mm, float))
        return -self._expected_costs(xy_mm.reshape(-1, self.task.n_particles, 2), "greedy")

    def exploration(self) -> float:
        """Probability of a random note in the current episode (``epsilon`` after ``epsilon_from_episode``
        episodes, else 0; optimism explores besides)."""
        c = self.config
        return float(c.epsilon) if self.episode >= c.epsilon_from_episode else 0.0

    def begin_rollout(self) -> None:
        """A greedy rollout starts: the greedy policy forgets the plays of the one before (the evaluations of
        :func:`~chladni_models.learning.train`, ``chladni evaluate`` and ``chladni control`` call it after each
        reset; a caller that does not is covered by the reset rule of ``memory_reset_mm``)."""
        self._memory[False].clear()

    def act(self, xy_mm: np.ndarray, explore: bool) -> int:
        """The note to play at ``xy_mm`` (P, 2) mm: least expected plays on the greedy plan (the learnt moves
        corrected by the episode's plays, ``memory_radius_mm``: successive calls are taken as one episode until
        :meth:`begin_rollout` or a position no play can have led to), or while training on the optimistic plan
        (after a way back to the nominal start, see ``start_fraction``; or the greedy plan in a
        ``greedy_fraction`` of the episodes)."""
        xy_mm = np.asarray(xy_mm, float).reshape(-1, 2)
        c = self.config
        if not explore:
            return self._greedy(xy_mm, self._memory[False])
        epsilon = self.exploration()
        if epsilon > 0 and self.rng.random() < epsilon:      # drawn only when used: without, the stream stays
            return int(self.rng.integers(self.n_notes))
        if self._returning:
            if self._return_left <= 0 or reached(xy_mm, self.start, c.start_radius_mm):
                self._returning = False
            else:
                self._return_left -= 1
                return self._least_cost(self._expected_costs(xy_mm[None], "start")[0])
        if self._greedy_episode:
            return self._greedy(xy_mm, self._memory[True])
        return self._least_cost(self._expected_costs(xy_mm[None], "explore")[0])

    def _least_cost(self, cost: np.ndarray) -> int:
        """The note of least ``cost`` (A,) of a training play. Ties (every note unknown and as promising) are
        broken at random, not towards the lowest note."""
        return int(np.argmin(cost + 1e-9 * self.rng.random(self.n_notes)))

    def _greedy(self, xy_mm: np.ndarray, memory: EpisodeMemory) -> int:
        """The greedy policy's note at ``xy_mm`` (P, 2), its learnt moves corrected by the episode's ``memory``
        (``memory_radius_mm``; without, a function of the position alone)."""
        return int(self._greedy_notes(xy_mm[None], [memory])[0])

    def act_rollouts(self, xy_mm: np.ndarray, rollouts: np.ndarray, first: np.ndarray) -> np.ndarray:
        """The greedy notes of several rollouts at once (the batch policy of
        :func:`~chladni_models.core.episodes.evaluate` on a vector environment): positions (m, P, 2) mm, the rollouts'
        numbers (m,), whether it is a rollout's first play (m,) -> notes (m,). Each rollout has its own memory
        (begun at its first play), and each note is the one :meth:`act` would choose in that rollout played
        alone after :meth:`begin_rollout`, bit for bit (:meth:`_greedy_notes`)."""
        memories = []
        for i, r in enumerate(np.asarray(rollouts).reshape(-1)):
            if bool(first[i]) or int(r) not in self._rollout_memories:
                self._rollout_memories[int(r)] = EpisodeMemory()
            memories.append(self._rollout_memories[int(r)])
        return self._greedy_notes(np.asarray(xy_mm, float).reshape(-1, self.task.n_particles, 2), memories)

    def _greedy_notes(self, xy_mm: np.ndarray, memories: list[EpisodeMemory]) -> np.ndarray:
        """The greedy notes (m,) of m rollouts at positions (m, P, 2), rollout i's moves corrected by
        ``memories[i]`` (which then records the play). The same numbers for a rollout whatever the others: the
        learnt statistics by one stacked product of one group per rollout (a matrix product over more rows need
        not round as one over a rollout's rows does), the corrections by :func:`correct_rollouts`, the lookahead
        element by element."""
        c = self.config
        p_count = self.task.n_particles
        move, spread, risk, plays = self.stats.statistics(xy_mm, groups=len(xy_mm))   # (m P, A, 2) ...
        if c.memory_radius_mm <= 0:
            return np.argmin(self._expected_costs(xy_mm, "greedy", (move, spread, risk, plays)), axis=1)
        for i, memory in enumerate(memories):
            memory.observe(xy_mm[i], c.memory_reset_mm)
        move = correct_rollouts(memories, xy_mm, move, c.memory_radius_mm, c.memory_prior_plays)
        notes = np.argmin(self._expected_costs(xy_mm, "greedy", (move, spread, risk, plays)), axis=1)
        for i, memory in enumerate(memories):
            rows = slice(i * p_count, (i + 1) * p_count)
            memory.played(xy_mm[i], int(notes[i]), move[rows, notes[i]])
        return notes

    # -- learning
    def add_episode(self, episode: Transitions) -> None:
        """Add one episode to the statistics, re-plan on schedule, and decide how the next episode begins."""
        c = self.config
        self.data = self.data.concat(episode)
        self.episode += 1
        for memory in self._memory.values():          # the next episode is a new one; the policy changes
            memory.clear()
        self._rollout_memories.clear()
        lost = ended_lost(episode.terminal, episode.next_state_mm, episode.goal_mm, self.task.tolerance_mm)
        self.stats.add(episode.state_mm, episode.action, episode.next_state_mm, lost)
        gap = max(c.plan_every, 1, int(np.ceil(c.plan_fraction * self.episode)))
        if self.episode <= c.plan_dense_episodes or self.episode - self._planned_at >= gap:
            self.plan()
        self._returning = self.start is not None and bool(self.rng.random() < c.start_fraction)
        self._return_left = c.start_plays
        # Drawn only when used, so that without it the generator's stream is what it was.
        self._greedy_episode = (c.greedy_fraction > 0 and self.episode >= c.greedy_from_episode
                                and bool(self.rng.random() < c.greedy_fraction))

    # -- persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """What the greedy policy needs: the statistics' output weights (A, F, 5), the soft counts (A, F) and the
        greedy plan (P, S)."""
        return {"rbf_weights": self.stats.weights.clone(), "counts": to_tensor(self.stats.counts),
                "values_greedy": to_tensor(self.values_greedy)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore weights saved by :meth:`state_dict`."""
        self.stats.set_weights(state["rbf_weights"])
        self.stats.counts = array_like(state["counts"], self.stats.counts, "counts")
        self.values_greedy = array_like(state["values_greedy"], self.values_greedy, "values_greedy")
        self._update_gradients()
        for memory in self._memory.values():
            memory.clear()
        self._rollout_memories.clear()

    def training_state(self) -> dict[str, Any]:
        """What training continues from: the normal equations and Woodbury inverses as updated, the counts, both
        plans (each warm-starts the next), the transitions, the generator and the episode's way back to the
        start (see :meth:`Learner.training_state`)."""
        st = self.stats
        return {"algo": self.algo, "episode": self.episode, "rng": generator_state(self.rng),
                "data": self.data.to_tensors(), "moment": to_tensor(st.moment), "plays": to_tensor(st.plays),
                "updates": to_tensor(st._updates), "inverse": to_tensor(st.inverse), "weights": st.weights.clone(),
                "counts": to_tensor(st.counts), "values_explore": to_tensor(self.values_explore),
                "values_start": to_tensor(self.values_start),
                "values_greedy": to_tensor(self.values_greedy), "returning": bool(self._returning),
                "return_left": int(self._return_left), "greedy_episode": bool(self._greedy_episode),
                "plans": int(self._plans),
                "planned_at": int(self._planned_at)}

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`training_state` (see :meth:`Learner.load_training_state`)."""
        check_training_state(self, state)
        st = self.stats
        arrays = {name: array_like(state[name], like, name)
                  for name, like in (("moment", st.moment), ("plays", st.plays), ("updates", st._updates),
                                     ("inverse", st.inverse), ("counts", st.counts),
                                     ("values_explore", self.values_explore), ("values_greedy", self.values_greedy),
                                     ("values_start", self.values_start))}
        weights = state["weights"]
        if tuple(weights.shape) != tuple(st.weights.shape):
            raise TrainingStateError(f"training state: weights {tuple(weights.shape)}, expected "
                                     f"{tuple(st.weights.shape)}")
        st.moment, st.plays, st._updates, st.inverse = (arrays[k] for k in ("moment", "plays", "updates", "inverse"))
        st.counts = arrays["counts"]
        st.set_weights(weights)
        self.values_explore, self.values_greedy = arrays["values_explore"], arrays["values_greedy"]
        self.values_start = arrays["values_start"]
        self.data = Transitions.from_tensors(state["data"])
        self.episode = int(state["episode"])
        self._returning, self._return_left = bool(state["returning"]), int(state["return_left"])
        self._greedy_episode = bool(state.get("greedy_episode", False))  # absent from states of older versions
        self._plans, self._planned_at = int(state["plans"]), int(state["planned_at"])
        self._update_gradients()
        for memory in self._memory.values():         # a checkpoint is taken between episodes: nothing to keep
            memory.clear()
        self._rollout_memories.clear()
        set_generator_state(self.rng, state["rng"])
