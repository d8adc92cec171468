"""``nfq-mlp``: the alternative to the RBF learner, neural fitted Q iteration with one MLP.

One tanh MLP with one output per note on positions and targets (goal-conditioned), hindsight relabelling of
every episode with later positions and random goals, fitted-Q iterations against a frozen copy of the network,
clipped double-Q targets over a small ensemble, normalised targets, terminal versus time-limit ends, any
gamma, and an optional count-based exploration bonus. It is not the default because on the lab's task it
learns less reliably than ``nfq`` (``docs/learning.md``, "``--algo nfq`` (default): design and measurements",
the table of what was tried); it is kept to compare against.

Read top to bottom: :class:`MLPConfig`, :class:`EnsembleMLP` (the networks), :class:`MLPLearner` (inputs,
acting, relabelling, fitted-Q iterations, persistence).

Two seeded torch streams, as in the learner's first version: one ``torch.Generator`` draws the initial weights
(and the Fourier matrix), another the mini-batches; no global torch state is touched.
"""

from __future__ import annotations

import copy
import itertools
import logging
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from chladni_models.core.task import Task, ended_lost, progress_reward, reached
from chladni_models.learning.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    PROBABILITY,
    Interval,
    LinearEpsilonConfig,
    TrainingStateError,
    Transitions,
    check_training_state,
    generator_state,
    scale_inputs,
    set_generator_state,
    task_goals,
)

__all__ = ["EnsembleMLP", "MLPConfig", "MLPLearner"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MLPConfig(LinearEpsilonConfig):
    """Hyper-parameters of the MLP learner (``--algo nfq-mlp``); see docs/learning.md for the measurements."""

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        **LinearEpsilonConfig._parameter_constraints,
        "gamma": PROBABILITY, "hidden": Interval(1, 4096), "ensemble": Interval(1, 64),
        "fourier_features": Interval(0, 4096), "fourier_scale": POSITIVE, "hindsight_future": NON_NEGATIVE,
        "hindsight_random": NON_NEGATIVE, "goal_margin_mm": NON_NEGATIVE, "iterations": AT_LEAST_ONE,
        "steps_per_iteration": AT_LEAST_ONE, "batch_size": Interval(1, 1_000_000), "learning_rate": POSITIVE,
        "weight_decay": NON_NEGATIVE, "count_bandwidth_mm": POSITIVE, "explore_bonus": NON_NEGATIVE,
        "greedy_penalty": NON_NEGATIVE}

    #: Discount factor of the Q-targets; 0 by default: Q = expected one-step progress (the gammas compared are in
    #: docs/learning.md, "``--algo nfq`` (default): design and measurements", the table of what was tried).
    gamma: float = 0.0
    #: Hidden layer widths of the shared network (one output per note).
    hidden: tuple[int, ...] = (64, 64)
    #: Independent networks in the ensemble; targets use the minimum over them (clipped double-Q) when >= 2.
    ensemble: int = 2
    #: Feed the targets as inputs so one network serves every target (required for hindsight relabelling).
    goal_conditioned: bool = True
    #: Also feed each particle's unit vector to its goal and its distance (scaled): the reward's own structure.
    direction_inputs: bool = True
    #: Random Fourier features of the positions (sin and cos of each), 0 = none; let the net resolve fine fields.
    fourier_features: int = 0
    #: Frequency scale of the Fourier features, cycles per plate width (standard deviation of the random matrix).
    fourier_scale: float = 3.0
    #: Extra relabelled copies of each transition with goals taken from later positions of the same episode.
    hindsight_future: int = 4
    #: Extra relabelled copies with goals drawn uniformly in the manipulation box.
    hindsight_random: int = 2
    #: Margin around the box spanned by starts and targets where the random relabelled goals are drawn, mm.
    goal_margin_mm: float = 5.0
    #: Fitted-Q iterations after each episode (each recomputes the targets from the previous iterate).
    iterations: int = 8
    #: Adam steps per fitted-Q iteration (mini-batches drawn with replacement).
    steps_per_iteration: int = 60
    #: Mini-batch size.
    batch_size: int = 1024
    #: Adam learning rate.
    learning_rate: float = 3e-3
    #: Adam (decoupled) weight decay, a mild regulariser.
    weight_decay: float = 1e-4
    #: Use the clipped double-Q target (greedy note from the mean, value from the minimum over the ensemble).
    double_q: bool = True
    #: Standardise the Q-targets (learnt in units of their standard deviation) so the loss scale is stable.
    normalise_targets: bool = True
    #: Bootstrap through time-limit ends (True, correct) or treat them as terminal like failures (False).
    bootstrap_truncated: bool = True
    #: Kernel bandwidth (mm) of the visit counts n_a(s) = sum over stored plays of a of exp(-|s - s_i|^2 / 2h^2).
    count_bandwidth_mm: float = 1.5
    #: Exploration bonus while training (0 = off): Q / std + bonus / sqrt(1 + n_a(s)).
    explore_bonus: float = 0.0
    #: Pessimism of the greedy policy (0 = off), the same term with a minus sign: rarely tried notes avoided.
    greedy_penalty: float = 0.0


class EnsembleMLP(torch.nn.Module):
    """E independent MLPs evaluated batched: inputs (n, D) -> Q (E, n, A). Tanh hidden layers, linear output.

    Parameters
    ----------
    n_inputs : int
        Input width D.
    hidden : tuple of int
        Hidden layer widths.
    n_outputs : int
        Outputs A (one per note).
    ensemble : int
        Members E.
    generator : torch.Generator, optional
        Source of the initial weights (uniform in +-1/sqrt(fan-in), drawn in float32 layer by layer, weights
        before biases); torch's global generator when omitted.
    """

    def __init__(self, n_inputs: int, hidden: tuple[int, ...], n_outputs: int, ensemble: int,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        sizes = [n_inputs, *hidden, n_outputs]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = 1.0 / math.sqrt(fan_in)
            w = torch.empty(ensemble, fan_in, fan_out).uniform_(-bound, bound, generator=generator)
            b = torch.empty(ensemble, 1, fan_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(torch.nn.Parameter(w))
            self.biases.append(torch.nn.Parameter(b))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Inputs (n, D) shared by every member, or (E, n, D) one batch per member -> (E, n, A)."""
        h = x.expand(len(self.weights[0]), *x.shape) if x.dim() == 2 else x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.tanh(h)
        return h


class MLPLearner:
    """The ``nfq-mlp`` learner: a goal-conditioned, hindsight-relabelled ensemble MLP, one output per note.

    Parameters
    ----------
    task : Task
        Targets, tolerance, plate size (inputs are scaled to it) and nominal start (the relabelling box).
    n_notes : int
        Number of notes A.
    config : MLPConfig
    seed : int
        Seeds the numpy draws (exploration, relabelled goals), the initial weights and the mini-batches (two
        separate torch Generators).
    """

    algo: ClassVar[str] = "nfq-mlp"

    def __init__(self, task: Task, n_notes: int, config: MLPConfig, seed: int) -> None:
        self.task, self.n_notes, self.config = task, n_notes, config
        self.rng = np.random.default_rng(seed)
        p = task.n_particles
        n_in = 2 * p * (2 if config.goal_conditioned else 1) + 2 * config.fourier_features
        if config.goal_conditioned and config.direction_inputs:
            n_in += 3 * p
        init = torch.Generator().manual_seed(seed)          # initial weights (Fourier matrix first, then the net)
        self.fourier = (torch.randn((2 * p, config.fourier_features), dtype=torch.float64, generator=init)
                        * config.fourier_scale)
        self.net = EnsembleMLP(n_in, tuple(config.hidden), n_notes, max(config.ensemble, 1), generator=init).double()
        self.optimizer = torch.optim.AdamW(self.net.parameters(), lr=config.learning_rate,
                                           weight_decay=config.weight_decay)
        self.scale = (0.0, 1.0)  # (mean, std) of the Q-targets: Q = mean + std * network output
        self.data = Transitions.empty(p)       # as observed
        self.replay = Transitions.empty(p)     # observed + relabelled
        self.episode = 0
        self.generator = torch.Generator().manual_seed(seed)  # mini-batches

    # -- acting
    def _inputs(self, xy_mm: np.ndarray, goal_mm: np.ndarray) -> torch.Tensor:
        """Network inputs (n, D) of positions and goals (n, P, 2) mm."""
        c = self.config
        pos = scale_inputs(xy_mm, self.task)
        parts = [pos]
        if c.fourier_features:
            phase = np.pi * pos @ self.fourier.numpy()   # inputs span 2 per plate width: pi = one cycle per width
            parts += [np.sin(phase), np.cos(phase)]
        if c.goal_conditioned:
            parts.append(scale_inputs(goal_mm, self.task))
            if c.direction_inputs:
                to_goal = np.asarray(goal_mm, float) - np.asarray(xy_mm, float)
                dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
                unit = np.divide(to_goal, dist, out=np.zeros_like(to_goal), where=dist > 0)
                size = float(max(self.task.plate_size_mm))
                parts += [unit.reshape(len(pos), -1), (dist / size).reshape(len(pos), -1)]
        return torch.as_tensor(np.concatenate(parts, axis=1))

    def _q_ensemble(self, xy_mm: np.ndarray, goal_mm: np.ndarray, net: EnsembleMLP | None = None) -> torch.Tensor:
        """Q of every member and note (E, n, A) of ``net`` (default the current network)."""
        with torch.no_grad():
            out = (self.net if net is None else net)(self._inputs(xy_mm, goal_mm))
        return self.scale[0] + self.scale[1] * out

    def q_values(self, xy_mm: np.ndarray, goal_mm: np.ndarray | None = None) -> np.ndarray:
        """Q of every note (ensemble mean) at positions (n, P, 2) mm for goals (n, P, 2) mm (default the task's
        targets): array (n, A), mm."""
        xy_mm = np.asarray(xy_mm, float)
        goal_mm = task_goals(self.task, xy_mm) if goal_mm is None else np.asarray(goal_mm, float)
        return self._q_ensemble(xy_mm, goal_mm).mean(0).numpy()

    def exploration(self) -> float:
        """Probability of a random note in the current episode (linear decay)."""
        return self.config.epsilon(self.episode)

    def visit_counts(self, xy_mm: np.ndarray) -> np.ndarray:
        """Kernel-weighted number of plays of each note stored near ``xy_mm`` (P, 2) mm: array (A,)."""
        d = self.data
        if len(d) == 0:
            return np.zeros(self.n_notes)
        sq = ((d.state_mm - np.asarray(xy_mm, float)[None]) ** 2).sum(axis=(1, 2))
        w = np.exp(-0.5 * sq / self.config.count_bandwidth_mm ** 2)
        return np.bincount(d.action, weights=w, minlength=self.n_notes)

    def act(self, xy_mm: np.ndarray, explore: bool) -> int:
        """The note to play at ``xy_mm`` (P, 2) mm for the task's target: greedy (optionally pessimistic about
        rarely tried notes), or while training epsilon-greedy plus the optional count-based bonus."""
        c = self.config
        if explore and self.rng.random() < self.exploration():
            return int(self.rng.integers(self.n_notes))
        score = self.q_values(xy_mm[None])[0] / self.scale[1]
        weight = c.explore_bonus if explore else -c.greedy_penalty
        if weight and self.episode > 0:
            score = score + weight / np.sqrt(1.0 + self.visit_counts(xy_mm))
        return int(np.argmax(score))

    # -- hindsight relabelling
    def relabel(self, episode: Transitions) -> Transitions:
        """The episode with extra copies for other goals; rewards and success recomputed with the known formula.

        A relabelled copy is terminal when the original ended off the plate (true whatever the goal) or when its
        next state is within tolerance of the new goal; it is not truncated unless the original was.
        """
        c = self.config
        n = len(episode)
        if not c.goal_conditioned or n == 0:
            return episode
        tol = self.task.tolerance_mm
        off_plate = ended_lost(episode.terminal, episode.next_state_mm, episode.goal_mm, tol)
        goals = []
        for _ in range(c.hindsight_future):
            later = self.rng.integers(np.arange(n), n)                      # a later step of the same episode
            goals.append(episode.next_state_mm[later])
        lo, hi = self.task.box(c.goal_margin_mm)
        for _ in range(c.hindsight_random):
            goals.append(lo + self.rng.random((n, *lo.shape)) * (hi - lo))
        out = episode
        for goal in goals:
            hit = reached(episode.next_state_mm, goal, tol)
            out = out.concat(Transitions(episode.state_mm, episode.action,
                                         progress_reward(episode.state_mm, episode.next_state_mm, goal),
                                         episode.next_state_mm, off_plate | hit, episode.truncated & ~hit, goal))
        return out

    # -- learning
    def add_episode(self, episode: Transitions) -> None:
        """Store one episode (and its relabelled copies), then run the fitted-Q iterations."""
        self.data = self.data.concat(episode)
        self.episode += 1
        self.replay = self.replay.concat(self.relabel(episode))
        self.fit()

    def targets(self, frozen: EnsembleMLP) -> np.ndarray:
        """Fitted-Q targets (n,) for the whole replay from the frozen previous iterate (clipped double-Q), mm."""
        c, d = self.config, self.replay
        q_next = self._q_ensemble(d.next_state_mm, d.goal_mm, frozen)          # (E, n, A)
        if c.double_q and q_next.shape[0] > 1:
            best = q_next.mean(0).argmax(1)
            value = q_next[:, torch.arange(len(best)), best].min(0).values
        else:
            value = q_next.mean(0).max(1).values
        end = d.terminal if c.bootstrap_truncated else (d.terminal | d.truncated)
        return d.reward + c.gamma * np.where(end, 0.0, value.numpy())

    def fit(self) -> None:
        """Fitted-Q iterations on the replay, each regressing on targets from a frozen copy of the network."""
        c, d = self.config, self.replay
        x = self._inputs(d.state_mm, d.goal_mm)
        action = torch.as_tensor(d.action)
        n = len(d)
        e = len(self.net.weights[0])
        for _ in range(c.iterations):
            frozen = copy.deepcopy(self.net)
            y = self.targets(frozen)
            if c.normalise_targets:
                # Refit the scale on the new targets and map the network onto it, so Q is unchanged by the rescaling.
                self._rescale_output((float(y.mean()), float(y.std()) + 1e-8))
            yt = torch.as_tensor((y - self.scale[0]) / self.scale[1])
            for _ in range(c.steps_per_iteration):
                idx = torch.randint(n, (e, min(c.batch_size, n)), generator=self.generator)
                out = self.net(x[idx])                                          # (E, B, A)
                pred = out.gather(2, action[idx][..., None])[..., 0]
                loss = ((pred - yt[idx]) ** 2).mean()
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
        logger.debug("episode %d: %d fitted-Q iterations on %d transitions", self.episode, c.iterations, n)

    def _rescale_output(self, new: tuple[float, float]) -> None:
        """Map the output layer from the target scale ``self.scale`` to ``new`` (mean, std) without changing Q."""
        old_mean, old_std = self.scale
        new_mean, new_std = new
        with torch.no_grad():
            w, b = self.net.weights[-1], self.net.biases[-1]
            w.mul_(old_std / new_std)
            b.mul_(old_std / new_std).add_((old_mean - new_mean) / new_std)
        self.scale = new

    # -- persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Weights of the ensemble and the target scale (``q_scale``: mean, std) to save."""
        state = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        state["q_scale"] = torch.tensor(self.scale, dtype=torch.float64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore weights saved by :meth:`state_dict`."""
        state = dict(state)
        scale = state.pop("q_scale")
        self.net.load_state_dict(state)
        self.scale = (float(scale[0]), float(scale[1]))

    def training_state(self) -> dict[str, Any]:
        """What training continues from: the ensemble's weights, the optimiser's state (Adam's moments and step
        counts), the target scale, the transitions as observed and the replay with its relabelled copies, the
        numpy and mini-batch generators' states (see :meth:`Learner.training_state`). The generator of the
        initial weights is used up when the learner is built and is not kept."""
        return {"algo": self.algo, "episode": self.episode, "rng": generator_state(self.rng),
                "generator": self.generator.get_state(),
                "net": {k: v.detach().clone() for k, v in self.net.state_dict().items()},
                "optimizer": copy.deepcopy(self.optimizer.state_dict()),
                "scale": [float(self.scale[0]), float(self.scale[1])],
                "data": self.data.to_tensors(), "replay": self.replay.to_tensors()}

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`training_state` (see :meth:`Learner.load_training_state`)."""
        check_training_state(self, state)
        try:
            self.net.load_state_dict(state["net"])
        except RuntimeError as exc:
            raise TrainingStateError(f"training state: {exc}") from None
        self.optimizer.load_state_dict(state["optimizer"])
        self.scale = (float(state["scale"][0]), float(state["scale"][1]))
        self.data = Transitions.from_tensors(state["data"])
        self.replay = Transitions.from_tensors(state["replay"])
        self.episode = int(state["episode"])
        self.generator.set_state(state["generator"])
        set_generator_state(self.rng, state["rng"])
