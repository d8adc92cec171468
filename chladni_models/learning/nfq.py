"""``nfq`` (the default learner): fitted Q iteration with gamma = 0 on a normalised Gaussian RBF network whose
per-note output is the mean move of a particle, fitted exactly by ridge regression.

The reward (the paper's Eq. 7-8) is the move projected on the unit vector to the goal, linear in the move, so
with gamma = 0 the goal-conditioned Q of *any* goal is ``Q(s, a; g) = sum_p m_a(s_p) . u(s_p, g_p)``: the
closed form of a goal-conditioned Q-network relabelled with every goal. One fit serves every target and every
particle; each episode only adds to the normal equations (Woodbury updates of the per-note inverses), so
training time is linear in the episodes. Training plays steer in stretches towards the target or towards goals
drawn in the manipulation box (goal-directed exploration), so the data covers the box and not only the greedy
path. The measurements behind the design are in ``docs/learning.md``.

Read top to bottom: :class:`RBFConfig`, :class:`RBFNetwork` (the regression), :class:`RBFLearner` (acting,
exploration, learning, persistence).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from chladni_models.core.errors import InvalidParameterError
from chladni_models.core.task import Task, ended_lost, reached
from chladni_models.learning.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    PROBABILITY,
    LinearEpsilonConfig,
    TrainingStateError,
    Transitions,
    array_like,
    check_training_state,
    from_tensor,
    generator_state,
    set_generator_state,
    task_goals,
    to_tensor,
)

__all__ = ["RBFConfig", "RBFLearner", "RBFNetwork"]

logger = logging.getLogger(__name__)

#: Memory of the RBF network's per-note Woodbury inverses at most, bytes (F features: 52 F^2 doubles; the default
#: box of one particle, F = 216, needs 19 MB, the whole plate at 2 mm 190 MB).
MAX_INVERSE_BYTES = 2e9


@dataclass(frozen=True)
class RBFConfig(LinearEpsilonConfig):
    """Hyper-parameters of the RBF learner (``--algo nfq``); see docs/learning.md for the measurements.

    There is no discount factor: the network learns the one-step progress (gamma = 0; the gammas compared are in
    docs/learning.md, "``--algo nfq`` (default): design and measurements", the table of what was tried), so Q is
    the expected reward of a play. Learning a longer horizon needs ``nfq-mlp`` (:class:`~.nfq_mlp.MLPConfig`).
    """

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        **LinearEpsilonConfig._parameter_constraints,
        "objective": ("progress", "squared_distance", "auto"), "rbf_spacing_mm": POSITIVE,
        "rbf_width_mm": POSITIVE, "rbf_margin_mm": NON_NEGATIVE, "loss_penalty": NON_NEGATIVE,
        "rbf_ridge": POSITIVE, "goal_margin_mm": NON_NEGATIVE, "explore_bonus": NON_NEGATIVE,
        "greedy_penalty": NON_NEGATIVE, "explore_goal_fraction": PROBABILITY, "explore_goal_steps": AT_LEAST_ONE}

    #: What the greedy policy maximises: "progress" (the reward, summed over particles), "squared_distance"
    #: (decrease of the summed squared distances to the targets) or "auto" (progress for one particle,
    #: squared_distance for several: summed progress lets an arrived particle wander off while the others move,
    #: the squared distances hold it still; docs/learning.md, "``--algo nfq`` (default): design and measurements",
    #: "Objective").
    objective: str = "auto"
    #: Spacing of the RBF centres, mm (a grid over the box around every start and target plus ``rbf_margin_mm``).
    rbf_spacing_mm: float = 2.0
    #: Width (standard deviation) of the RBF units, mm.
    rbf_width_mm: float = 1.5
    #: Margin around the box spanned by start and target covered by RBF centres, mm.
    rbf_margin_mm: float = 8.0
    #: Weight of the learnt risk of losing a particle: Q -= penalty * risk * (distance, or squared distance,
    #: still to go): a lost particle forfeits the rest of the task.
    loss_penalty: float = 1.0
    #: Each RBF unit outputs a linear function of the offset from its centre instead of a constant (3 times the
    #: weights): resolves fields that change within a unit's width.
    rbf_local_linear: bool = False
    #: Ridge penalty of the RBF output weights (pulls the move of rarely tried notes towards 0, so Q -> 0).
    rbf_ridge: float = 0.02
    #: Margin around the box spanned by starts and targets where exploration goals are drawn, mm.
    goal_margin_mm: float = 5.0
    #: Exploration bonus while training (0 = off): Q + bonus * (relative posterior std of the move, 1 for a note
    #: never played nearby), mm.
    explore_bonus: float = 0.0
    #: Pessimism of the greedy policy (0 = off), the same term with a minus sign: rarely tried notes avoided.
    greedy_penalty: float = 0.0
    #: An exploration play picks the note least known at the particle's position (largest posterior spread)
    #: instead of a uniformly random one (from the second episode on).
    explore_untried: bool = False
    #: Goal-directed exploration: probability that a stretch of ``explore_goal_steps`` training plays steers
    #: towards a goal drawn uniformly in the manipulation box (starts, targets, ``goal_margin_mm``) instead of
    #: the task's target. The learnt moves serve every goal, so these plays teach the task too, and they cover
    #: the box (around the start as well) instead of only the way the greedy policy goes.
    explore_goal_fraction: float = 0.5
    #: Plays per stretch of goal-directed exploration (a stretch also ends when its goal is reached).
    explore_goal_steps: int = 25


class RBFNetwork:
    """Normalised Gaussian RBF network; per note, linear outputs: the mean move of a particle and a loss risk.

    Hidden unit j responds ``exp(-|s - c_j|^2 / 2 w^2)``, normalised to sum 1 over the units (so outputs far from
    the centres are those of the nearest ones). Note a's output ``m_a(s) = phi(s) @ W[a]`` (mm) is fitted by ridge
    regression on the moves ``s' - s`` observed after playing a; the ridge pulls rarely tried notes towards "does
    not move" (Q = 0), neither attractive nor repulsive. A third output per note regresses whether the play
    lost a particle (the episode ended without success), and Q subtracts that risk times what was still to go.

    Why a vector output: the reward is the move projected on the unit vector to the goal (Eq. 7-8), linear in
    the move, so with gamma = 0 the goal-conditioned Q for *any* goal is ``Q(s, a; g) = m_a(s) . u(s, g)``, and
    hindsight relabelling of a transition with every goal is exactly the regression of both components of the
    move. One regression then serves every target and every particle (each particle's move is a sample of the
    same note's field at its own position), and the normal equations are sums over transitions: each episode
    only adds to them, so a refit costs the same after 10 or 10,000 episodes.

    Parameters
    ----------
    task : Task
        The centres form a grid over one box around every particle's start and target.
    n_notes : int
        Number of notes A.
    config : RBFConfig
        Reads ``objective``, ``rbf_*`` and ``loss_penalty``.
    """

    #: Outputs per note: move x, move y (mm) and the loss indicator.
    n_outputs: ClassVar[int] = 3

    def __init__(self, task: Task, n_notes: int, config: RBFConfig) -> None:
        lo, hi = task.box(config.rbf_margin_mm)
        lo, hi = lo.min(axis=0), hi.max(axis=0)                                # one box around every particle
        axes = [np.arange(lo[k], hi[k] + 1e-9, config.rbf_spacing_mm) for k in range(2)]
        gx, gy = np.meshgrid(*axes)
        self.centres = np.stack([gx.ravel(), gy.ravel()], axis=1)              # (F, 2) mm
        self.width = config.rbf_width_mm
        self.ridge = config.rbf_ridge
        self.n_notes = n_notes
        self.objective = config.objective
        self.local_linear = config.rbf_local_linear
        if self.objective == "auto":
            self.objective = "progress" if task.n_particles == 1 else "squared_distance"
        f = len(self.centres) * (3 if self.local_linear else 1)
        if n_notes * f * f * 8 > MAX_INVERSE_BYTES:
            raise InvalidParameterError(
                "rbf_spacing_mm", f"{config.rbf_spacing_mm:g} over the {hi[0] - lo[0]:g} x {hi[1] - lo[1]:g} mm box "
                                  f"gives {f:,} features per note, whose {n_notes} inverses would need "
                                  f"{n_notes * f * f * 8 / 1e9:.1f} GB (at most {MAX_INVERSE_BYTES / 1e9:g} GB): a "
                                  f"larger rbf_spacing_mm or a smaller rbf_margin_mm")
        self.n_features = f
        # Per note, sum of phi [s' - s, lost]^T: the move and whether the episode ended with a particle lost (and
        # whatever else a subclass regresses on the same features, :meth:`_regressands`).
        self.moment = np.zeros((n_notes, f, self.n_outputs))
        self.plays = np.zeros(n_notes, np.int64)
        self._updates = np.zeros(n_notes, np.int64)                            # Woodbury updates per note
        # (sum of phi phi^T + ridge I)^-1 per note, updated by the Woodbury identity: an episode costs
        # O(F^2 n) instead of a fresh O(F^3) solve per note (F = 361 units for the two-particle task).
        self.inverse = np.broadcast_to(np.eye(f) / self.ridge, (n_notes, f, f)).copy()
        self.weights = torch.zeros((n_notes, f, self.n_outputs), dtype=torch.float64)
        self._flat = np.zeros((f, self.n_outputs * n_notes))                   # weights as (F, A 3) for matmul
        self.loss_penalty = config.loss_penalty

    def features(self, xy_mm: np.ndarray) -> np.ndarray:
        """Normalised unit responses, positions (..., 2) mm -> (n, F) with n the number of positions."""
        sq = ((np.asarray(xy_mm, float).reshape(-1, 1, 2) - self.centres[None]) ** 2).sum(-1)
        logits = -0.5 * sq / self.width ** 2
        logits -= logits.max(axis=1, keepdims=True)
        phi = np.exp(logits)
        phi /= phi.sum(axis=1, keepdims=True)
        if not self.local_linear:
            return phi
        offset = (np.asarray(xy_mm, float).reshape(-1, 1, 2) - self.centres[None]) / self.width
        return np.concatenate([phi, phi * offset[..., 0], phi * offset[..., 1]], axis=1)

    def _outputs(self, xy_mm: np.ndarray) -> np.ndarray:
        xy_mm = np.asarray(xy_mm, float)
        out = self.features(xy_mm) @ self._flat                               # (n P, A 3)
        return out.reshape(*xy_mm.shape[:-1], self.n_notes, self.n_outputs)

    def moves(self, xy_mm: np.ndarray) -> np.ndarray:
        """Learnt mean move of every note, positions (n, P, 2) mm -> (n, P, A, 2) mm."""
        return self._outputs(xy_mm)[..., :2]

    def loss_risk(self, xy_mm: np.ndarray) -> np.ndarray:
        """Learnt probability that a play loses a particle (off the plate, or where the rig cannot follow it),
        positions (n, P, 2) -> (n, A), summed over particles and clipped to [0, 1]."""
        return self._risk(self._outputs(xy_mm))

    @staticmethod
    def _risk(outputs: np.ndarray) -> np.ndarray:
        """Loss risk (n, A) from the outputs (n, P, A, 3): the risk column summed over particles, in [0, 1]."""
        return np.clip(outputs[..., 2].sum(axis=1), 0.0, 1.0)

    def q(self, xy_mm: np.ndarray, goal_mm: np.ndarray) -> np.ndarray:
        """Q of every note, positions (n, P, 2) and goals (n, P, 2) -> (n, A).

        ``objective="progress"``: the expected reward (the moves projected on the unit vectors to the goals,
        summed over particles), mm. ``"squared_distance"``: the expected decrease of the summed squared
        distances to the goals, ``sum_p 2 m . (g - s) - |m|^2`` (mm^2, noise ignored): far particles weigh
        more and a particle at its goal is kept still, the rule of the greedy controller.
        """
        to_goal = np.asarray(goal_mm, float) - np.asarray(xy_mm, float)
        out = self._outputs(xy_mm)
        move = out[..., :2]                                                    # (n, P, A, 2)
        risk = self._risk(out)                                                 # (n, A)
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        if self.objective == "squared_distance":
            gain = 2.0 * np.einsum("npak,npk->na", move, to_goal) - (move ** 2).sum(axis=(1, 3))
            at_stake = (dist[..., 0] ** 2).sum(axis=1)
        else:
            unit = np.divide(to_goal, dist, out=np.zeros_like(to_goal), where=dist > 0)
            gain = np.einsum("npak,npk->na", move, unit)
            at_stake = dist[..., 0].sum(axis=1)
        # A lost particle forfeits what was still to gain: the distance (squared) still to go.
        return gain - self.loss_penalty * risk * at_stake[:, None]

    def add(self, xy_mm: np.ndarray, action: np.ndarray, next_xy_mm: np.ndarray,
            lost: np.ndarray | None = None) -> None:
        """Add transitions (n, P, 2) -> (n, P, 2) under notes ``action`` (n,), ``lost`` (n,) True where the play
        lost a particle (the episode ended without success), and refit the notes they played."""
        xy_mm, next_xy_mm = np.asarray(xy_mm, float), np.asarray(next_xy_mm, float)
        n, p = xy_mm.shape[:2]
        phi = self.features(xy_mm)                                             # (n P, F)
        lost = np.zeros(n, bool) if lost is None else np.asarray(lost, bool)
        # Which particle was lost is not observed: each particle of that play shares the loss (1 / P each).
        move = self._regressands((next_xy_mm - xy_mm).reshape(-1, 2), np.repeat(lost / p, p))
        note = np.repeat(np.asarray(action, np.int64), p)
        played = np.unique(note)
        for a in played:
            rows = note == a
            pa = phi[rows]                                                     # (k, F)
            inv = self.inverse[a]
            ip = inv @ pa.T                                                    # (F, k)
            inv -= ip @ np.linalg.solve(np.eye(len(pa)) + pa @ ip, ip.T)
            self._updates[a] += 1
            if self._updates[a] % 16 == 0:       # rounding breaks the symmetry slowly: restore it now and then
                inv += inv.T
                inv *= 0.5
            self.moment[a] += pa.T @ move[rows]
            self.plays[a] += int(rows.sum())
        self.set_weights(self.inverse[played] @ self.moment[played], played)

    def _regressands(self, move_mm: np.ndarray, lost_share: np.ndarray) -> np.ndarray:
        """The outputs regressed per particle-play: moves (m, 2) mm and loss shares (m,) -> (m, n_outputs)."""
        return np.concatenate([move_mm, lost_share[:, None]], axis=1)

    def set_weights(self, weights: np.ndarray | torch.Tensor, notes: np.ndarray | None = None) -> None:
        """Set the output weights (k, F, 3) of ``notes`` (k,), or all of them (A, F, 3): move x, move y, risk."""
        weights = torch.as_tensor(weights, dtype=torch.float64)
        if notes is None:
            self.weights = weights.clone()
        else:
            self.weights[torch.as_tensor(notes)] = weights
        self._flat = self.weights.numpy().transpose(1, 0, 2).reshape(self.n_features, -1).copy()

    def uncertainty(self, xy_mm: np.ndarray) -> np.ndarray:
        """How little is known of every note's move at ``xy_mm`` (P, 2): array (P, A) in (0, 1].

        The ridge posterior variance ``phi^T (G_a + ridge I)^-1 phi`` relative to its prior value
        ``phi^T phi / ridge``: 1 where note a was never played nearby, about ``ridge / (ridge + n)`` after n plays
        there. Only the units that respond at ``xy_mm`` are used (the others contribute nothing).
        """
        phi = self.features(xy_mm)                                             # (P, F)
        out = np.empty((len(phi), self.n_notes))
        for i, ph in enumerate(phi):
            idx = np.flatnonzero(np.abs(ph) > 1e-4 * np.abs(ph).max())
            v = ph[idx]
            sub = self.inverse[:, idx[:, None], idx[None, :]]                  # (A, k, k)
            out[i] = np.einsum("k,akl,l->a", v, sub, v) * self.ridge / (v @ v)
        return np.clip(out, 1e-12, 1.0)


class RBFLearner:
    """The ``nfq`` learner: greedy (or epsilon-greedy, goal-directed while training) on the Q of the RBF moves.

    Parameters
    ----------
    task : Task
        Targets, tolerance, plate size and nominal start (the RBF centres cover the box around start and target).
    n_notes : int
        Number of notes A.
    config : RBFConfig
    seed : int
        Seeds every draw of the learner (one numpy Generator: exploration notes and goals).
    """

    algo: ClassVar[str] = "nfq"

    def __init__(self, task: Task, n_notes: int, config: RBFConfig, seed: int) -> None:
        self.task, self.n_notes, self.config = task, n_notes, config
        self.rng = np.random.default_rng(seed)
        self.rbf = RBFNetwork(task, n_notes, config)
        self.data = Transitions.empty(task.n_particles)
        self.episode = 0
        self._explore_goal: np.ndarray | None = None     # goal of the current exploration stretch (None: target)
        self._stretch_left = 0

    # -- acting
    def q_values(self, xy_mm: np.ndarray, goal_mm: np.ndarray | None = None) -> np.ndarray:
        """Q of every note at positions (n, P, 2) mm for goals (n, P, 2) mm (default the task's targets): (n, A)."""
        xy_mm = np.asarray(xy_mm, float)
        goal_mm = task_goals(self.task, xy_mm) if goal_mm is None else np.asarray(goal_mm, float)
        return self.rbf.q(xy_mm, goal_mm)

    def exploration(self) -> float:
        """Probability of a random note in the current episode (linear decay)."""
        return self.config.epsilon(self.episode)

    def act(self, xy_mm: np.ndarray, explore: bool) -> int:
        """The note to play at ``xy_mm`` (P, 2) mm: greedy for the task's target (optionally pessimistic about
        rarely tried notes), or while training epsilon-greedy on Q for the current stretch's goal (the target or
        an exploration goal, see ``explore_goal_fraction``), plus the optional exploration bonus."""
        c = self.config
        if explore and self.rng.random() < self.exploration():
            if c.explore_untried and self.episode > 0:
                # The note least known here (ties broken at random), rather than any note.
                spread = self.rbf.uncertainty(xy_mm).sum(0)
                return int(np.argmax(spread + 1e-6 * self.rng.random(self.n_notes)))
            return int(self.rng.integers(self.n_notes))
        goal = self._behaviour_goal(xy_mm) if explore else None
        score = self.q_values(xy_mm[None], None if goal is None else goal[None])[0]
        weight = c.explore_bonus if explore else -c.greedy_penalty
        if weight:
            # Optimism (training) or pessimism (greedy) in proportion to the posterior spread of the move.
            score = score + weight * np.sqrt(self.rbf.uncertainty(xy_mm).sum(0))
        return int(np.argmax(score))

    def _behaviour_goal(self, xy_mm: np.ndarray) -> np.ndarray | None:
        """Goal steered towards by a training play: the task's target (None) or the current exploration goal."""
        c = self.config
        if c.explore_goal_fraction <= 0 or self.episode == 0:
            return None
        if self._explore_goal is not None and reached(xy_mm, self._explore_goal, self.task.tolerance_mm):
            self._stretch_left = 0
        if self._stretch_left <= 0:
            self._stretch_left = c.explore_goal_steps
            self._explore_goal = None
            if self.rng.random() < c.explore_goal_fraction:
                lo, hi = self.task.box(c.goal_margin_mm)
                self._explore_goal = lo + self.rng.random(lo.shape) * (hi - lo)
        self._stretch_left -= 1
        return self._explore_goal

    # -- learning
    def add_episode(self, episode: Transitions) -> None:
        """Store one episode and add its plays to the normal equations (no replay, no refit of the past)."""
        self.data = self.data.concat(episode)
        self.episode += 1
        self._stretch_left = 0                             # the next episode starts a new stretch
        lost = ended_lost(episode.terminal, episode.next_state_mm, episode.goal_mm, self.task.tolerance_mm)
        self.rbf.add(episode.state_mm, episode.action, episode.next_state_mm, lost)

    # -- persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The output weights (A, F, 3) to save."""
        return {"rbf_weights": self.rbf.weights.clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore weights saved by :meth:`state_dict`."""
        self.rbf.set_weights(state["rbf_weights"])

    def training_state(self) -> dict[str, Any]:
        """What training continues from: the normal equations as updated so far (the Woodbury inverses are kept,
        not recomputed, since a fresh inverse would differ in the last bits), the weights, the transitions, the
        generator's state and the current exploration stretch (see :meth:`Learner.training_state`)."""
        rbf = self.rbf
        return {"algo": self.algo, "episode": self.episode, "rng": generator_state(self.rng),
                "data": self.data.to_tensors(),
                "explore_goal": None if self._explore_goal is None else to_tensor(self._explore_goal),
                "stretch_left": int(self._stretch_left),
                "moment": to_tensor(rbf.moment), "plays": to_tensor(rbf.plays), "updates": to_tensor(rbf._updates),
                "inverse": to_tensor(rbf.inverse), "weights": rbf.weights.clone()}

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`training_state` (see :meth:`Learner.load_training_state`)."""
        check_training_state(self, state)
        rbf = self.rbf
        moment = array_like(state["moment"], rbf.moment, "moment")
        plays = array_like(state["plays"], rbf.plays, "plays")
        updates = array_like(state["updates"], rbf._updates, "updates")
        inverse = array_like(state["inverse"], rbf.inverse, "inverse")
        weights = state["weights"]
        if tuple(weights.shape) != tuple(rbf.weights.shape):
            raise TrainingStateError(f"training state: weights {tuple(weights.shape)}, expected "
                                     f"{tuple(rbf.weights.shape)}")
        rbf.moment, rbf.plays, rbf._updates, rbf.inverse = moment, plays, updates, inverse
        rbf.set_weights(weights)
        self.data = Transitions.from_tensors(state["data"])
        self.episode = int(state["episode"])
        goal = state["explore_goal"]
        self._explore_goal = None if goal is None else from_tensor(goal)
        self._stretch_left = int(state["stretch_left"])
        set_generator_state(self.rng, state["rng"])
