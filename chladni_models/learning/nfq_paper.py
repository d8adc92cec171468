"""``nfq-paper``: the lab's published Algorithm 1 (Latifi, Kopitca, Zhou, IEEE Access 2020).

One 2P-7-1 network per note (sigmoid hidden units, linear output) on positions scaled to the plate,
epsilon-greedy exploration, and after every episode a Levenberg-Marquardt refit of every note's network on all
of its transitions so far, to the targets ``R + gamma * max_b Q_{k-1}(s', b)`` computed with the networks of the
previous episode. The choices made where the paper is ambiguous are fields of :class:`PaperConfig` (the table
in ``docs/learning.md``).

Read top to bottom: :class:`PaperConfig`, :class:`PaperNetworks` (the 52 networks, batched), the targets
(:func:`q_targets_paper`), the batched LM fit (:func:`levenberg_marquardt`) and :class:`PaperLearner`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from chladni_models.core.task import Task
from chladni_models.learning.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    PROBABILITY,
    CheckedConfig,
    Interval,
    TrainingStateError,
    Transitions,
    check_training_state,
    generator_state,
    scale_inputs,
    set_generator_state,
)

__all__ = ["PaperConfig", "PaperLearner", "PaperNetworks", "levenberg_marquardt", "q_targets_paper"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PaperConfig(CheckedConfig):
    """Hyper-parameters of the paper's Algorithm 1 (``--algo nfq-paper``)."""

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        "gamma": PROBABILITY, "epsilon": PROBABILITY, "hidden": Interval(1, 4096), "lm_iterations": NON_NEGATIVE,
        "lm_mu": POSITIVE, "lm_mu_decrease": AT_LEAST_ONE, "lm_mu_increase": AT_LEAST_ONE, "lm_mu_max": POSITIVE,
        "lm_min_grad": NON_NEGATIVE, "lm_rel_tol": NON_NEGATIVE, "validation_fraction": Interval(0, 1, "left"),
        "max_fail": AT_LEAST_ONE, "ridge": NON_NEGATIVE}

    #: Discount factor gamma of the Q-targets (paper: 0.9).
    gamma: float = 0.9
    #: The paper's epsilon = 0.8, read as the probability of playing the greedy note (20% random notes).
    epsilon: float = 0.8
    #: True: ``epsilon`` is the probability of the greedy note (our reading); False: of a random note.
    epsilon_is_greedy_probability: bool = True
    #: Hidden sigmoid units of each note's network (paper: 7).
    hidden: int = 7
    #: Maximum LM iterations per refit (MATLAB trainlm: 1000 epochs; warm-started refits change little per episode).
    lm_iterations: int = 25
    #: Initial LM damping mu (MATLAB trainlm: 0.001).
    lm_mu: float = 1e-3
    #: Factor dividing mu after an accepted step (MATLAB: 0.1 multiplies).
    lm_mu_decrease: float = 10.0
    #: Factor multiplying mu after a rejected step (MATLAB: 10).
    lm_mu_increase: float = 10.0
    #: A note's refit stops once mu exceeds this (MATLAB: 1e10).
    lm_mu_max: float = 1e10
    #: A note's refit stops once the gradient of its squared error is below this (MATLAB min_grad: 1e-7).
    lm_min_grad: float = 1e-7
    #: A note's refit also stops when an accepted step lowers its squared error by less than this fraction (ours).
    lm_rel_tol: float = 1e-4
    #: Fraction of each note's transitions held out for validation stopping (MATLAB fitnet default 0.15; 0 = off).
    validation_fraction: float = 0.15
    #: Refit stops after this many consecutive validation increases (MATLAB max_fail: 6).
    max_fail: int = 6
    #: Refit from the previous episode's weights (True, as MATLAB's ``train(net, ...)``) or re-initialise.
    warm_start: bool = True
    #: Ridge penalty on the weights in the LM normal equations (0 = the published, unregularised fit).
    ridge: float = 0.0


class PaperNetworks:
    """One 2P-H-1 network per note (sigmoid hidden, linear output), stored batched over the notes (float64).

    Parameters are ``w1`` (A, H, D), ``b1`` (A, H), ``w2`` (A, H), ``b2`` (A,) with A notes, H hidden units and
    D = 2P scaled inputs.
    """

    def __init__(self, n_notes: int, n_inputs: int, hidden: int, generator: torch.Generator) -> None:
        self.shape = (n_notes, hidden, n_inputs)
        self.params = self.initial_params(generator)

    def initial_params(self, generator: torch.Generator) -> torch.Tensor:
        """Fresh weights (A, n_params) drawn with ``generator``: uniform in +-1/sqrt(fan-in), output bias 0."""
        a, h, d = self.shape
        # Uniform in +-1/sqrt(fan-in), the usual small initialisation (MATLAB's Nguyen-Widrow is similar in scale).
        w1 = (torch.rand((a, h, d), generator=generator, dtype=torch.float64) * 2 - 1) / math.sqrt(d)
        b1 = (torch.rand((a, h), generator=generator, dtype=torch.float64) * 2 - 1) / math.sqrt(d)
        w2 = (torch.rand((a, h), generator=generator, dtype=torch.float64) * 2 - 1) / math.sqrt(h)
        b2 = torch.zeros((a, 1), dtype=torch.float64)
        return torch.cat([w1.reshape(a, -1), b1, w2, b2], dim=1)

    @property
    def n_params(self) -> int:
        """Parameters per note's network: H*D + H + H + 1."""
        _, h, d = self.shape
        return h * d + 2 * h + 1

    def _unpack(self, params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        a, h, d = self.shape
        w1 = params[:, : h * d].reshape(a, h, d)
        b1 = params[:, h * d: h * d + h]
        w2 = params[:, h * d + h: h * d + 2 * h]
        b2 = params[:, -1]
        return w1, b1, w2, b2

    def q_all(self, x: torch.Tensor, params: torch.Tensor | None = None) -> torch.Tensor:
        """Q of every note at inputs ``x`` (n, D): array (n, A)."""
        w1, b1, w2, b2 = self._unpack(self.params if params is None else params)
        hid = torch.sigmoid(torch.einsum("nd,ahd->nah", x, w1) + b1)
        return torch.einsum("nah,ah->na", hid, w2) + b2

    def forward_rows(self, x: torch.Tensor, note: torch.Tensor,
                     params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Row i through note ``note[i]``'s network: inputs (n, D) -> outputs (n,) and Jacobian (n, n_params)
        with respect to that note's weights."""
        w1, b1, w2, b2 = (t[note] for t in self._unpack(params))
        hid = torch.sigmoid(torch.einsum("nd,nhd->nh", x, w1) + b1)
        out = (hid * w2).sum(1) + b2
        g = w2 * hid * (1 - hid)                                           # d out / d (hidden pre-activation)
        jac = torch.cat([(g[:, :, None] * x[:, None, :]).flatten(1), g, hid, torch.ones_like(out)[:, None]], dim=1)
        return out, jac


def q_targets_paper(reward: np.ndarray, next_q: np.ndarray, terminal: np.ndarray, gamma: float) -> np.ndarray:
    """The paper's targets ``R + gamma * max_b Q_{k-1}(s', b)`` (no bootstrapping where ``terminal``).

    Parameters
    ----------
    reward : array (n,)
    next_q : array (n, A)
        Q of every note at the next states, from the networks of the previous episode.
    terminal : bool array (n,)
    gamma : float
    """
    return reward + gamma * np.where(terminal, 0.0, next_q.max(axis=1))


def levenberg_marquardt(nets: PaperNetworks, x: torch.Tensor, note: torch.Tensor, y: torch.Tensor,
                        train: torch.Tensor, config: PaperConfig) -> tuple[torch.Tensor, np.ndarray]:
    """Fit every note's network at once by Levenberg-Marquardt (batched over notes), with validation stopping.

    The rows of all notes are kept flat (no padding to the most played note): per-note normal equations are
    accumulated with ``index_add``, solved in one batch, and each note has its own damping and stopping.

    Parameters
    ----------
    nets : PaperNetworks
        Starting weights (``nets.params``); not modified.
    x : tensor (n, D)
        Scaled inputs of every transition.
    note : int tensor (n,)
        The note (network) of each row.
    y : tensor (n,)
        Targets.
    train : bool tensor (n,)
        Training rows; the others are the validation rows of their note.
    config : PaperConfig

    Returns
    -------
    params : tensor (A, n_params)
        The fitted weights (best on validation for notes that have validation rows).
    iterations : int array (A,)
        LM iterations used per note.
    """
    order = torch.argsort(note, stable=True)                  # rows grouped by note: J_a^T J_a per segment
    x, note, y, train = x[order], note[order], y[order], train[order]
    bounds = np.searchsorted(note.numpy(), np.arange(nets.shape[0] + 1))
    params = nets.params.clone()
    n_notes, n_par = params.shape
    tm = train.to(torch.float64)
    vm = 1.0 - tm
    has_val = torch.zeros(n_notes, dtype=torch.float64).index_add_(0, note, vm) > 0
    active = torch.zeros(n_notes, dtype=torch.float64).index_add_(0, note, tm) > 0
    mu = torch.full((n_notes,), config.lm_mu, dtype=torch.float64)
    eye = torch.eye(n_par, dtype=torch.float64)

    def per_note(values: torch.Tensor) -> torch.Tensor:
        return torch.zeros(n_notes, dtype=torch.float64).index_add_(0, note, values)

    out, jac = nets.forward_rows(x, note, params)
    err = (y - out) * tm
    sse = per_note(err ** 2)
    best_val = per_note((y - out) ** 2 * vm)
    best = params.clone()
    fails = torch.zeros(n_notes, dtype=torch.int64)
    iterations = np.zeros(n_notes, dtype=np.int64)
    for _ in range(config.lm_iterations):
        if not bool(active.any()):
            break
        jm = jac * tm[:, None]
        jtj = torch.zeros((n_notes, n_par, n_par), dtype=torch.float64)
        for a in np.flatnonzero(active.numpy()):
            seg = jm[bounds[a]:bounds[a + 1]]
            jtj[a] = seg.T @ seg
        jte = torch.zeros((n_notes, n_par), dtype=torch.float64).index_add_(0, note, jm * err[:, None])
        active = active & (jte.abs().amax(1) >= config.lm_min_grad)
        reg = config.ridge * params
        lhs = jtj + (mu + config.ridge)[:, None, None] * eye
        lhs = torch.where(torch.isfinite(lhs), lhs, 0.0)
        step, info = torch.linalg.solve_ex(lhs, (jte - reg)[..., None])
        step = step[..., 0]
        solved = (info == 0) & torch.isfinite(step).all(1)          # a singular system counts as a rejected step
        step = torch.where((solved & active)[:, None], step, 0.0)
        trial = params + step
        t_out, t_jac = nets.forward_rows(x, note, trial)
        t_err = (y - t_out) * tm
        t_sse = per_note(t_err ** 2)
        penalty_now = config.ridge * (params ** 2).sum(1)
        penalty_new = config.ridge * (trial ** 2).sum(1)
        accept = active & solved & torch.isfinite(t_sse) & (t_sse + penalty_new < sse + penalty_now)
        params = torch.where(accept[:, None], trial, params)
        row_ok = accept[note]
        out = torch.where(row_ok, t_out, out)
        jac = torch.where(row_ok[:, None], t_jac, jac)
        err = torch.where(row_ok, t_err, err)
        converged = accept & (sse - t_sse <= config.lm_rel_tol * sse)
        sse = torch.where(accept, t_sse, sse)
        mu = torch.where(accept, mu / config.lm_mu_decrease, mu * config.lm_mu_increase)
        iterations += active.numpy().astype(np.int64)
        # Validation stopping (MATLAB's max_fail): count accepted steps that do not improve the held-out error.
        val = per_note((y - out) ** 2 * vm)
        improved = accept & (val < best_val)
        worse = accept & ~improved & has_val
        best_val = torch.where(improved, val, best_val)
        best = torch.where((improved | (accept & ~has_val))[:, None], params, best)
        fails = torch.where(improved, torch.zeros_like(fails), fails + worse.to(torch.int64))
        active = active & (mu < config.lm_mu_max) & (fails < config.max_fail) & ~converged
    return best, iterations


class PaperLearner:
    """The paper's Algorithm 1: per-note networks, epsilon-greedy, LM refit of every note after every episode.

    Parameters
    ----------
    task : Task
        Targets, tolerance and plate size (inputs are scaled to the plate).
    n_notes : int
        Number of notes A.
    config : PaperConfig
    seed : int
        Seeds the exploration and validation draws (numpy) and the initial weights (a torch Generator).
    """

    algo: ClassVar[str] = "nfq-paper"

    def __init__(self, task: Task, n_notes: int, config: PaperConfig, seed: int) -> None:
        self.task, self.n_notes, self.config = task, n_notes, config
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.nets = PaperNetworks(n_notes, 2 * task.n_particles, config.hidden, self.generator)
        self.data = Transitions.empty(task.n_particles)
        self.episode = 0

    # -- acting
    def q_values(self, xy_mm: np.ndarray, goal_mm: np.ndarray | None = None) -> np.ndarray:
        """Q of every note at positions ``xy_mm`` (n, P, 2): array (n, A). The goal is fixed in this mode."""
        with torch.no_grad():
            return self.nets.q_all(torch.as_tensor(scale_inputs(xy_mm, self.task))).numpy()

    def exploration(self) -> float:
        """Probability of a random note in the current episode."""
        c = self.config
        return 1.0 - c.epsilon if c.epsilon_is_greedy_probability else c.epsilon

    def act(self, xy_mm: np.ndarray, explore: bool) -> int:
        """The note to play at ``xy_mm`` (P, 2): greedy, or epsilon-greedy when ``explore``."""
        if explore and self.rng.random() < self.exploration():
            return int(self.rng.integers(self.n_notes))
        return int(np.argmax(self.q_values(xy_mm[None])[0]))

    # -- learning
    def add_episode(self, episode: Transitions) -> None:
        """Store one episode's transitions and refit every note's network (the end of Algorithm 1's loop)."""
        self.data = self.data.concat(episode)
        self.episode += 1
        self.fit()

    def fit(self) -> None:
        """Refit every note's network on all its transitions to R + gamma max_b Q_{k-1}(s', b)."""
        c, d = self.config, self.data
        targets = q_targets_paper(d.reward, self.q_values(d.next_state_mm), d.terminal, c.gamma)
        x = scale_inputs(d.state_mm, self.task)
        counts = np.bincount(d.action, minlength=self.n_notes)
        # Validation rows: a fraction of each note's transitions, for notes with at least 10 of them.
        held = (self.rng.random(len(d)) < c.validation_fraction) & (counts[d.action] >= 10)
        if not c.warm_start:
            self.nets.params = self.nets.initial_params(self.generator)
        params, its = levenberg_marquardt(self.nets, torch.as_tensor(x), torch.as_tensor(d.action),
                                          torch.as_tensor(targets), torch.as_tensor(~held), c)
        self.nets.params = params
        logger.debug("episode %d: LM refit, median %d iterations", self.episode, int(np.median(its)))

    # -- persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Weights to save."""
        return {"params": self.nets.params.clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore weights saved by :meth:`state_dict`."""
        self.nets.params = state["params"].to(torch.float64).clone()

    def training_state(self) -> dict[str, Any]:
        """What training continues from: the networks' weights, every transition (each refit uses all of them),
        the numpy generator's and the weight generator's states (see :meth:`Learner.training_state`)."""
        return {"algo": self.algo, "episode": self.episode, "rng": generator_state(self.rng),
                "generator": self.generator.get_state(), "params": self.nets.params.clone(),
                "data": self.data.to_tensors()}

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`training_state` (see :meth:`Learner.load_training_state`)."""
        check_training_state(self, state)
        params = state["params"]
        if tuple(params.shape) != tuple(self.nets.params.shape) or params.dtype != torch.float64:
            raise TrainingStateError(f"training state: params {params.dtype} {tuple(params.shape)}, expected "
                                     f"{self.nets.params.dtype} {tuple(self.nets.params.shape)}")
        self.nets.params = params.clone()
        self.data = Transitions.from_tensors(state["data"])
        self.episode = int(state["episode"])
        self.generator.set_state(state["generator"])
        set_generator_state(self.rng, state["rng"])
