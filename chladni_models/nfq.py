"""Model-free control by Neural Fitted Q iteration: the lab's Algorithm 1 and a reliable variant.

Both learners see the task only through a Gymnasium environment (observations = particle positions in mm,
Discrete actions = notes, the paper's progress reward, ``terminated`` on success or a particle leaving the
plate, ``truncated`` at the step limit). They never read the plate model: everything they know about the plate
comes from the transitions they observe. The task itself (targets, tolerance) is given by the user, as it is on
the real rig; the plate size is read from the observation space's bounds.

Two algorithms, selected by the type of the configuration passed to :func:`train`:

``nfq-paper`` (:class:`PaperConfig`)
    The published Algorithm 1 (Latifi et al., IEEE Access 2020): one 2P-7-1 network per note (sigmoid hidden
    units, linear output) on inputs scaled to the plate, epsilon-greedy exploration, and after every episode a
    Levenberg-Marquardt refit of every note's network on all of its transitions so far, to the targets
    ``R + gamma * max_b Q_{k-1}(s', b)`` computed with the networks of the previous episode.

``nfq`` (:class:`NFQConfig`, the default)
    Fitted Q iteration with gamma = 0 on a normalised Gaussian RBF network whose per-note output is the mean
    move of a particle, fitted exactly by ridge regression. The reward is linear in the move, so this is the
    closed form of a goal-conditioned Q-network relabelled with every goal: ``Q(s, a; g) = sum_p m_a(s_p) .
    u(s_p, g_p)``. One fit serves every target and every particle; each episode only adds to the normal
    equations (Woodbury updates of the per-note inverses), so training time is linear in the episodes.
    Training plays steer in stretches towards the target or towards goals drawn in the manipulation box
    (goal-directed exploration), so the data covers the box and not only the greedy path.
    ``network="mlp"`` keeps the measured alternative: one MLP with one output per note on positions and
    targets, hindsight relabelling, fitted-Q iterations against a frozen copy, clipped double-Q targets over a
    small ensemble, normalised targets, terminal versus time-limit ends, any gamma.

The choices made where the paper is ambiguous, and the measurements behind the ``nfq`` design, are in
``docs/learning.md``. Everything is seeded: the same seed gives the same networks and the same numbers.
"""

from __future__ import annotations

import copy
import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

__all__ = [
    "ALGORITHMS",
    "EpisodeRecord",
    "EvaluationResult",
    "NFQConfig",
    "NFQLearner",
    "PaperConfig",
    "PaperLearner",
    "Task",
    "Transitions",
    "config_from_dict",
    "evaluate",
    "make_learner",
    "q_targets_paper",
    "rollout",
    "train",
]

logger = logging.getLogger(__name__)

#: Names of the algorithms, as accepted by ``chladni train --algo``.
ALGORITHMS = ("nfq", "nfq-paper")


# ====================================================================== configuration
@dataclass(frozen=True)
class PaperConfig:
    """Hyper-parameters of the paper's Algorithm 1 (``--algo nfq-paper``)."""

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

    @property
    def algo(self) -> str:
        """The algorithm's name."""
        return "nfq-paper"


@dataclass(frozen=True)
class NFQConfig:
    """Hyper-parameters of the reliable variant (``--algo nfq``); see docs/learning.md for the measurements."""

    #: Discount factor of the Q-targets; 0 (the measured best, docs/learning.md): Q = expected one-step progress.
    gamma: float = 0.0
    #: "rbf" (= "auto"): normalised Gaussian radial-basis network whose per-note outputs are the mean move of a
    #: particle, fitted exactly by ridge regression (gamma 0, any number of particles); "mlp": tanh multi-layer
    #: ensemble trained by Adam (goal-conditioned, hindsight relabelling, double-Q, any gamma).
    network: str = "auto"
    #: What the rbf network's greedy policy maximises: "progress" (the reward, summed over particles),
    #: "squared_distance" (decrease of the summed squared distances to the targets) or "auto" (progress for
    #: one particle, squared_distance for several; measured in docs/benchmarks.md).
    objective: str = "auto"
    #: Spacing of the RBF centres, mm (a grid over the box around every start and target plus ``rbf_margin_mm``).
    rbf_spacing_mm: float = 2.0
    #: Width (standard deviation) of the RBF units, mm.
    rbf_width_mm: float = 1.5
    #: Margin around the box spanned by start and target covered by RBF centres, mm.
    rbf_margin_mm: float = 8.0
    #: Weight of the learnt risk of losing a particle (rbf): Q -= penalty * risk * (distance, or squared
    #: distance, still to go): a lost particle forfeits the rest of the task.
    loss_penalty: float = 1.0
    #: Each RBF unit outputs a linear function of the offset from its centre instead of a constant (3 times the
    #: weights): resolves fields that change within a unit's width.
    rbf_local_linear: bool = False
    #: Ridge penalty of the RBF output weights (pulls the move of rarely tried notes towards 0, so Q -> 0).
    rbf_ridge: float = 0.02
    #: mlp only: hidden layer widths of the shared network (one output per note); the fields down to
    #: ``normalise_targets`` configure the mlp alone (but ``goal_margin_mm``, shared with the rbf).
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
    #: Margin in mm around the box spanned by starts and targets where random goals are drawn (the mlp's
    #: relabelled goals, the rbf's goal-directed exploration).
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
    #: mlp: kernel bandwidth (mm) of the visit counts n_a(s) = sum over stored plays of a of exp(-|s - s_i|^2 / 2h^2).
    count_bandwidth_mm: float = 1.5
    #: Exploration bonus while training (0 = off): rbf: Q + bonus * (relative posterior std of the move, 1 for
    #: a note never played nearby), mm; mlp: Q / std + bonus / sqrt(1 + n_a(s)).
    explore_bonus: float = 0.0
    #: Pessimism of the greedy policy (0 = off), the same terms with a minus sign: rarely tried notes avoided.
    greedy_penalty: float = 0.0
    #: rbf: an exploration play picks the note least known at the particle's position (largest posterior
    #: spread) instead of a uniformly random one (from the second episode on).
    explore_untried: bool = False
    #: Goal-directed exploration (rbf): probability that a stretch of ``explore_goal_steps`` training plays
    #: steers towards a goal drawn uniformly in the manipulation box (starts, targets, ``goal_margin_mm``)
    #: instead of the task's target. The learnt moves serve every goal, so these plays teach the task too,
    #: and they cover the box (around the start as well) instead of only the way the greedy policy goes.
    explore_goal_fraction: float = 0.5
    #: Plays per stretch of goal-directed exploration (a stretch also ends when its goal is reached).
    explore_goal_steps: int = 25
    #: Probability of a random note in the first episode.
    epsilon_start: float = 1.0
    #: Probability of a random note from episode ``epsilon_decay_episodes`` on (linear in between).
    epsilon_end: float = 0.3
    #: Episodes over which the exploration probability decays linearly.
    epsilon_decay_episodes: int = 6

    @property
    def algo(self) -> str:
        """The algorithm's name."""
        return "nfq"


Config = PaperConfig | NFQConfig


def config_from_dict(algo: str, values: dict[str, Any] | None = None) -> Config:
    """Build the configuration of ``algo`` from a JSON-like dict (unknown keys raise ``ValueError``)."""
    cls = {"nfq": NFQConfig, "nfq-paper": PaperConfig}.get(algo)
    if cls is None:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {', '.join(ALGORITHMS)}")
    values = dict(values or {})
    known = set(cls.__dataclass_fields__)
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {algo} setting(s): {', '.join(unknown)}")
    if "hidden" in values and isinstance(values["hidden"], list):
        values["hidden"] = tuple(values["hidden"])
    return cls(**values)


# ====================================================================== task and data
@dataclass(frozen=True)
class Task:
    """What the user asks for: targets and tolerance (known on the real rig too), plus the plate size.

    Parameters
    ----------
    target_mm : array (P, 2)
        Target of each particle, mm.
    tolerance_mm : float
        Success when every particle is within this distance of its target.
    plate_size_mm : (float, float)
        Plate width and height in mm (inputs are scaled to it).
    start_mm : array (P, 2), optional
        The nominal start (used only to place the relabelled goals and the delta_Q probe states).
    """

    target_mm: np.ndarray
    tolerance_mm: float
    plate_size_mm: tuple[float, float]
    start_mm: np.ndarray | None = None

    @property
    def n_particles(self) -> int:
        """Number of particles P."""
        return int(np.asarray(self.target_mm).reshape(-1, 2).shape[0])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"target_mm": np.asarray(self.target_mm, float).reshape(-1, 2).tolist(),
                "tolerance_mm": float(self.tolerance_mm),
                "plate_size_mm": [float(v) for v in self.plate_size_mm],
                "start_mm": None if self.start_mm is None else np.asarray(self.start_mm, float).reshape(-1, 2).tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Task:
        """Inverse of :meth:`to_dict`."""
        return cls(np.asarray(d["target_mm"], float), float(d["tolerance_mm"]), tuple(d["plate_size_mm"]),
                   None if d.get("start_mm") is None else np.asarray(d["start_mm"], float))

    @classmethod
    def from_env(cls, env: Any, target_mm: Any, tolerance_mm: float, start_mm: Any = None) -> Task:
        """The task with the plate size taken from the bounds of ``env.observation_space``."""
        space = env.observation_space
        high = np.asarray(space.high, float).reshape(-1, 2)
        low = np.asarray(space.low, float).reshape(-1, 2)
        if not (np.all(np.isfinite(high)) and np.all(np.isfinite(low))):
            raise ValueError("the observation space has no finite bounds: cannot scale inputs to the plate")
        size = (float(high[:, 0].max() - low[:, 0].min()), float(high[:, 1].max() - low[:, 1].min()))
        target = np.asarray(target_mm, float).reshape(-1, 2)
        return cls(target, float(tolerance_mm), size,
                   None if start_mm is None else np.asarray(start_mm, float).reshape(-1, 2))


class Transitions(NamedTuple):
    """A batch of transitions, numpy arrays with a leading batch axis of length n.

    ``state_mm`` and ``next_state_mm`` are (n, P, 2) positions in mm, ``goal_mm`` (n, P, 2) the targets the
    reward refers to, ``action`` (n,) note indices, ``reward`` (n,) in mm, ``terminal`` (n,) True when the episode
    ended there (success or off plate: no bootstrapping), ``truncated`` (n,) True at the time limit.
    """

    state_mm: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_state_mm: np.ndarray
    terminal: np.ndarray
    truncated: np.ndarray
    goal_mm: np.ndarray

    @classmethod
    def empty(cls, n_particles: int) -> Transitions:
        """A batch of no transitions."""
        z = np.zeros((0, n_particles, 2))
        return cls(z, np.zeros(0, np.int64), np.zeros(0), z.copy(), np.zeros(0, bool), np.zeros(0, bool), z.copy())

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.action.shape[0])

    def concat(self, other: Transitions) -> Transitions:
        """This batch followed by ``other``."""
        return Transitions(*(np.concatenate([a, b]) for a, b in zip(self, other, strict=True)))


class EpisodeRecord(NamedTuple):
    """Per-episode learning-log entry: ``episode`` (1-based), ``return_``, ``steps``, ``success``, ``n_transitions``
    (stored so far, before relabelling), ``delta_q`` (Eq. 10 over the probe states), ``epsilon``."""

    episode: int
    return_: float
    steps: int
    success: bool
    n_transitions: int
    delta_q: float
    epsilon: float


class EvaluationResult(NamedTuple):
    """Greedy rollouts: per-rollout ``success`` (bool), ``steps`` (plays until the end), ``return_60`` (sum of the
    rewards over the first 60 plays) and ``off_plate`` (bool), arrays (n_rollouts,)."""

    success: np.ndarray
    steps: np.ndarray
    return_60: np.ndarray
    off_plate: np.ndarray

    def summary(self) -> dict[str, Any]:
        """Success rate, steps to target (median and quartiles over successful rollouts; NaN when none), share
        of rollouts that lost a particle or timed out, mean and std of the 60-step return (the keys of
        ``chladni simulate --json``)."""
        ok = self.steps[self.success]
        q = np.percentile(ok, [25, 50, 75]) if ok.size else [math.nan] * 3
        return {"rollouts": int(self.success.size), "success_rate": float(self.success.mean()),
                "lost_rate": float(self.off_plate.mean()),
                "timeout_rate": float((~self.success & ~self.off_plate).mean()),
                "median_steps": float(q[1]), "steps_q25": float(q[0]), "steps_q75": float(q[2]),
                "mean_steps": float(ok.mean()) if ok.size else math.nan,
                "return_60": float(self.return_60.mean()), "return_60_std": float(self.return_60.std())}


def progress_reward(state_mm: np.ndarray, next_state_mm: np.ndarray, goal_mm: np.ndarray) -> np.ndarray:
    """The paper's reward (Eq. 7-8) for any goal: signed projection of each displacement on the unit vector
    towards that particle's goal, summed over particles. Arrays (n, P, 2) -> (n,) in mm."""
    to_goal = goal_mm - state_mm
    norm = np.linalg.norm(to_goal, axis=-1, keepdims=True)
    unit = np.divide(to_goal, norm, out=np.zeros_like(to_goal), where=norm > 0)
    return ((next_state_mm - state_mm) * unit).sum(axis=(-1, -2))


def reached(xy_mm: np.ndarray, goal_mm: np.ndarray, tolerance_mm: float) -> np.ndarray:
    """True where every particle is within ``tolerance_mm`` of its goal; arrays (..., P, 2) -> (...)."""
    return np.all(np.linalg.norm(xy_mm - goal_mm, axis=-1) <= tolerance_mm, axis=-1)


def _scale(xy_mm: np.ndarray, task: Task) -> np.ndarray:
    """Positions (n, P, 2) mm -> inputs in [-1, 1] over the plate, flattened to (n, 2P)."""
    size = np.asarray(task.plate_size_mm, float)
    return (2.0 * np.asarray(xy_mm, float) / size - 1.0).reshape(len(xy_mm), -1)


def _probe_states(task: Task, n: int = 256, margin_mm: float = 5.0, seed: int = 12345) -> np.ndarray:
    """Fixed states (n, P, 2) in the manipulation area (the box spanned by start and target, plus a margin)."""
    lo, hi = _manipulation_box(task, margin_mm)
    rng = np.random.default_rng(seed)
    return lo + rng.random((n, *lo.shape)) * (hi - lo)


def _manipulation_box(task: Task, margin_mm: float) -> tuple[np.ndarray, np.ndarray]:
    target = np.asarray(task.target_mm, float).reshape(-1, 2)
    start = target if task.start_mm is None else np.asarray(task.start_mm, float).reshape(-1, 2)
    size = np.asarray(task.plate_size_mm, float)
    lo = np.clip(np.minimum(start, target) - margin_mm, 0.0, size)
    hi = np.clip(np.maximum(start, target) + margin_mm, 0.0, size)
    return lo, hi


# ====================================================================== paper mode: Algorithm 1
class PaperNetworks:
    """One 2P-H-1 network per note (sigmoid hidden, linear output), stored batched over the notes (float64).

    Parameters are ``w1`` (A, H, D), ``b1`` (A, H), ``w2`` (A, H), ``b2`` (A,) with A notes, H hidden units and
    D = 2P scaled inputs.
    """

    def __init__(self, n_notes: int, n_inputs: int, hidden: int, generator: torch.Generator) -> None:
        self.shape = (n_notes, hidden, n_inputs)
        self.params = self._init(generator)

    def _init(self, generator: torch.Generator) -> torch.Tensor:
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
    """The paper's Algorithm 1: per-note networks, epsilon-greedy, LM refit of every note after every episode."""

    algo = "nfq-paper"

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
            return self.nets.q_all(torch.as_tensor(_scale(xy_mm, self.task))).numpy()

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
        x = _scale(d.state_mm, self.task)
        counts = np.bincount(d.action, minlength=self.n_notes)
        # Validation rows: a fraction of each note's transitions, for notes with at least 10 of them.
        held = (self.rng.random(len(d)) < c.validation_fraction) & (counts[d.action] >= 10)
        if not c.warm_start:
            self.nets.params = self.nets._init(self.generator)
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


# ====================================================================== nfq: the reliable variant
class EnsembleMLP(torch.nn.Module):
    """E independent MLPs evaluated batched: inputs (n, D) -> Q (E, n, A). Tanh hidden layers, linear output."""

    def __init__(self, n_inputs: int, hidden: tuple[int, ...], n_outputs: int, ensemble: int) -> None:
        super().__init__()
        sizes = [n_inputs, *hidden, n_outputs]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(torch.nn.Parameter(torch.empty(ensemble, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(torch.nn.Parameter(torch.empty(ensemble, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Inputs (n, D) shared by every member, or (E, n, D) one batch per member -> (E, n, A)."""
        h = x.expand(len(self.weights[0]), *x.shape) if x.dim() == 2 else x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.tanh(h)
        return h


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
    """

    def __init__(self, task: Task, n_notes: int, config: NFQConfig) -> None:
        lo, hi = _manipulation_box(task, config.rbf_margin_mm)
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
        if self.objective not in ("progress", "squared_distance"):
            raise ValueError(f"objective must be 'progress', 'squared_distance' or 'auto', got {config.objective!r}")
        f = len(self.centres) * (3 if self.local_linear else 1)
        self.n_features = f
        # Per note, sum of phi [s' - s, lost]^T: the move and whether the episode ended with a particle lost.
        self.moment = np.zeros((n_notes, f, 3))
        self.plays = np.zeros(n_notes, np.int64)
        self._updates = np.zeros(n_notes, np.int64)                            # Woodbury updates per note
        # (sum of phi phi^T + ridge I)^-1 per note, updated by the Woodbury identity: an episode costs
        # O(F^2 n) instead of a fresh O(F^3) solve per note (F = 361 units for the two-particle task).
        self.inverse = np.broadcast_to(np.eye(f) / self.ridge, (n_notes, f, f)).copy()
        self.weights = torch.zeros((n_notes, f, 3), dtype=torch.float64)
        self._flat = np.zeros((f, 3 * n_notes))                                # weights as (F, A 3) for matmul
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
        return out.reshape(*xy_mm.shape[:-1], self.n_notes, 3)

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
        move = np.concatenate([(next_xy_mm - xy_mm).reshape(-1, 2),
                               np.repeat(lost / p, p)[:, None]], axis=1)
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


class NFQLearner:
    """The ``nfq`` learner: the RBF move network (default) or the goal-conditioned, hindsight-relabelled
    ensemble MLP with one output per note (``network="mlp"``)."""

    algo = "nfq"

    def __init__(self, task: Task, n_notes: int, config: NFQConfig, seed: int) -> None:
        self.task, self.n_notes, self.config = task, n_notes, config
        self.rng = np.random.default_rng(seed)
        torch.manual_seed(seed)
        p = task.n_particles
        n_in = 2 * p * (2 if config.goal_conditioned else 1) + 2 * config.fourier_features
        if config.goal_conditioned and config.direction_inputs:
            n_in += 3 * p
        self.fourier = torch.randn((2 * p, config.fourier_features), dtype=torch.float64) * config.fourier_scale
        kind = "rbf" if config.network == "auto" else config.network
        if kind not in ("rbf", "mlp"):
            raise ValueError(f"network must be 'rbf', 'mlp' or 'auto', got {config.network!r}")
        if kind == "rbf" and config.gamma != 0:
            raise ValueError("the rbf network learns the one-step progress (gamma = 0); use network='mlp' for "
                             "gamma > 0")
        self.rbf = RBFNetwork(task, n_notes, config) if kind == "rbf" else None
        self.net = EnsembleMLP(n_in, tuple(config.hidden), n_notes, max(config.ensemble, 1)).double()
        # Building an optimizer imports torch's compiler stack (about 2 s): only the mlp needs one.
        self.optimizer = (torch.optim.AdamW(self.net.parameters(), lr=config.learning_rate,
                                            weight_decay=config.weight_decay) if self.rbf is None else None)
        self.scale = (0.0, 1.0)  # (mean, std) of the Q-targets: Q = mean + std * network output
        self.data = Transitions.empty(task.n_particles)     # as observed
        self.replay = Transitions.empty(task.n_particles)   # observed + relabelled
        self.episode = 0
        self.generator = torch.Generator().manual_seed(seed)
        self._explore_goal: np.ndarray | None = None     # goal of the current exploration stretch (None: target)
        self._stretch_left = 0

    # -- acting
    def _inputs(self, xy_mm: np.ndarray, goal_mm: np.ndarray) -> torch.Tensor:
        c = self.config
        pos = _scale(xy_mm, self.task)
        parts = [pos]
        if c.fourier_features:
            phase = np.pi * pos @ self.fourier.numpy()   # inputs span 2 per plate width: pi = one cycle per width
            parts += [np.sin(phase), np.cos(phase)]
        if c.goal_conditioned:
            parts.append(_scale(goal_mm, self.task))
            if c.direction_inputs:
                to_goal = np.asarray(goal_mm, float) - np.asarray(xy_mm, float)
                dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
                unit = np.divide(to_goal, dist, out=np.zeros_like(to_goal), where=dist > 0)
                size = float(max(self.task.plate_size_mm))
                parts += [unit.reshape(len(pos), -1), (dist / size).reshape(len(pos), -1)]
        return torch.as_tensor(np.concatenate(parts, axis=1))

    def _q_ensemble(self, xy_mm: np.ndarray, goal_mm: np.ndarray, net: Any = None) -> torch.Tensor:
        if self.rbf is not None:
            return torch.as_tensor((net or self.rbf).q(xy_mm, goal_mm))[None]
        with torch.no_grad():
            out = (net or self.net)(self._inputs(xy_mm, goal_mm))
        return self.scale[0] + self.scale[1] * out

    def q_values(self, xy_mm: np.ndarray, goal_mm: np.ndarray | None = None) -> np.ndarray:
        """Q of every note (ensemble mean) at positions (n, P, 2) for goals (n, P, 2) or the task's target."""
        xy_mm = np.asarray(xy_mm, float)
        if goal_mm is None:
            goal_mm = np.broadcast_to(np.asarray(self.task.target_mm, float).reshape(-1, 2), xy_mm.shape)
        return self._q_ensemble(xy_mm, np.asarray(goal_mm, float)).mean(0).numpy()

    def exploration(self) -> float:
        """Probability of a random note in the current episode (linear decay)."""
        c = self.config
        if c.epsilon_decay_episodes <= 0:
            return c.epsilon_end
        frac = min(self.episode / c.epsilon_decay_episodes, 1.0)
        return c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)

    def visit_counts(self, xy_mm: np.ndarray) -> np.ndarray:
        """Kernel-weighted number of plays of each note stored near ``xy_mm`` (P, 2): array (A,)."""
        d = self.data
        if len(d) == 0:
            return np.zeros(self.n_notes)
        sq = ((d.state_mm - np.asarray(xy_mm, float)[None]) ** 2).sum(axis=(1, 2))
        w = np.exp(-0.5 * sq / self.config.count_bandwidth_mm ** 2)
        return np.bincount(d.action, weights=w, minlength=self.n_notes)

    def act(self, xy_mm: np.ndarray, explore: bool) -> int:
        """The note to play at ``xy_mm`` (P, 2): greedy for the task's target (optionally pessimistic about rarely
        tried notes), or while training epsilon-greedy on Q for the current stretch's goal (the target or an
        exploration goal, see ``explore_goal_fraction``), plus the optional exploration bonus."""
        c = self.config
        if explore and self.rng.random() < self.exploration():
            if c.explore_untried and self.rbf is not None and self.episode > 0:
                # The note least known here (ties broken at random), rather than any note.
                spread = self.rbf.uncertainty(xy_mm).sum(0)
                return int(np.argmax(spread + 1e-6 * self.rng.random(self.n_notes)))
            return int(self.rng.integers(self.n_notes))
        goal = self._behaviour_goal(xy_mm) if explore else None
        score = self.q_values(xy_mm[None], None if goal is None else goal[None])[0] / self.scale[1]
        weight = c.explore_bonus if explore else -c.greedy_penalty
        if weight and self.rbf is not None:
            # Optimism (training) or pessimism (greedy) in proportion to the posterior spread of the move.
            score = score + weight * np.sqrt(self.rbf.uncertainty(xy_mm).sum(0))
        elif weight and self.episode > 0:
            score = score + weight / np.sqrt(1.0 + self.visit_counts(xy_mm))
        return int(np.argmax(score))

    def _behaviour_goal(self, xy_mm: np.ndarray) -> np.ndarray | None:
        """Goal steered towards by a training play: the task's target (None) or the current exploration goal."""
        c = self.config
        if c.explore_goal_fraction <= 0 or self.rbf is None or self.episode == 0:
            return None
        if self._explore_goal is not None and reached(xy_mm, self._explore_goal, self.task.tolerance_mm):
            self._stretch_left = 0
        if self._stretch_left <= 0:
            self._stretch_left = c.explore_goal_steps
            self._explore_goal = None
            if self.rng.random() < c.explore_goal_fraction:
                lo, hi = _manipulation_box(self.task, c.goal_margin_mm)
                self._explore_goal = lo + self.rng.random(lo.shape) * (hi - lo)
        self._stretch_left -= 1
        return self._explore_goal

    # -- hindsight relabelling
    def relabel(self, episode: Transitions) -> Transitions:
        """The episode with extra copies for other goals; rewards and success recomputed with the known formula.

        A relabelled copy is terminal when the original ended off the plate (true whatever the goal) or when its
        next state is within tolerance of the new goal; it is not truncated unless the original was.
        """
        c = self.config
        n = len(episode)
        if not c.goal_conditioned or self.rbf is not None or n == 0:
            return episode
        success = reached(episode.next_state_mm, episode.goal_mm, self.task.tolerance_mm)
        off_plate = episode.terminal & ~success
        goals = []
        for _ in range(c.hindsight_future):
            later = self.rng.integers(np.arange(n), n)                      # a later step of the same episode
            goals.append(episode.next_state_mm[later])
        lo, hi = _manipulation_box(self.task, c.goal_margin_mm)
        for _ in range(c.hindsight_random):
            goals.append(lo + self.rng.random((n, *lo.shape)) * (hi - lo))
        out = episode
        for goal in goals:
            hit = reached(episode.next_state_mm, goal, self.task.tolerance_mm)
            out = out.concat(Transitions(episode.state_mm, episode.action,
                                         progress_reward(episode.state_mm, episode.next_state_mm, goal),
                                         episode.next_state_mm, off_plate | hit, episode.truncated & ~hit, goal))
        return out

    # -- learning
    def add_episode(self, episode: Transitions) -> None:
        """Store one episode (and its relabelled copies), then run the fitted-Q iterations."""
        self.data = self.data.concat(episode)
        self.episode += 1
        self._stretch_left = 0                             # the next episode starts a new stretch
        if self.rbf is not None:        # the normal equations only grow: no replay, no refit of the past
            lost = episode.terminal & ~reached(episode.next_state_mm, episode.goal_mm, self.task.tolerance_mm)
            self.rbf.add(episode.state_mm, episode.action, episode.next_state_mm, lost)
            return
        self.replay = self.replay.concat(self.relabel(episode))
        self.fit()

    def targets(self, frozen: torch.nn.Module) -> np.ndarray:
        """Fitted-Q targets for the whole replay from the frozen previous iterate (clipped double-Q)."""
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
                new = (float(y.mean()), float(y.std()) + 1e-8)
                self._rescale_output(new)
            yt = torch.as_tensor((y - self.scale[0]) / self.scale[1])
            for _ in range(c.steps_per_iteration):
                idx = torch.randint(n, (e, min(c.batch_size, n)), generator=self.generator)
                xb = x[idx]                                                     # (E, B, D)
                out = self.net(xb)                                              # (E, B, A)
                pred = out.gather(2, action[idx][..., None])[..., 0]
                loss = ((pred - yt[idx]) ** 2).mean()
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()

    def _rescale_output(self, new: tuple[float, float]) -> None:
        old_mean, old_std = self.scale
        new_mean, new_std = new
        with torch.no_grad():
            w, b = self.net.weights[-1], self.net.biases[-1]
            w.mul_(old_std / new_std)
            b.mul_(old_std / new_std).add_((old_mean - new_mean) / new_std)
        self.scale = new

    # -- persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Weights and target scale to save."""
        if self.rbf is not None:
            return {"rbf_weights": self.rbf.weights.clone()}
        state = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        state["q_scale"] = torch.tensor(self.scale, dtype=torch.float64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore weights saved by :meth:`state_dict`."""
        state = dict(state)
        if self.rbf is not None:
            self.rbf.set_weights(state["rbf_weights"])
            return
        scale = state.pop("q_scale")
        self.net.load_state_dict(state)
        self.scale = (float(scale[0]), float(scale[1]))


Learner = PaperLearner | NFQLearner


def make_learner(task: Task, n_notes: int, config: Config, seed: int) -> Learner:
    """The learner for ``config``'s algorithm."""
    if isinstance(config, PaperConfig):
        return PaperLearner(task, n_notes, config, seed)
    if isinstance(config, NFQConfig):
        return NFQLearner(task, n_notes, config, seed)
    raise TypeError(f"not a learner configuration: {config!r}")


# ====================================================================== interaction with the environment
def _as_xy(obs: Any, n_particles: int) -> np.ndarray:
    return np.asarray(obs, dtype=float).reshape(n_particles, 2)


def rollout(env: Any, policy: Callable[[np.ndarray], int], task: Task, max_steps: int,
            seed: int | None = None) -> tuple[Transitions, bool]:
    """Play one episode of at most ``max_steps`` notes chosen by ``policy(xy_mm)``.

    Returns the transitions (goal = the task's target) and whether the episode ended in success (every particle
    within tolerance). The environment's own truncation is respected; ``max_steps`` adds a limit of ours.
    """
    obs, _ = env.reset(seed=seed)
    p = task.n_particles
    goal = np.asarray(task.target_mm, float).reshape(p, 2)
    xy = _as_xy(obs, p)
    rows: list[tuple] = []
    success = False
    for t in range(max_steps):
        action = int(policy(xy))
        obs, reward, terminated, truncated, _info = env.step(action)
        nxt = _as_xy(obs, p)
        if not np.all(np.isfinite(nxt)):       # a particle that left the plate may be reported as NaN
            nxt = np.where(np.isfinite(nxt).all(axis=-1, keepdims=True), nxt, xy)
        success = bool(terminated) and bool(reached(nxt, goal, task.tolerance_mm))
        truncated = bool(truncated) or (t + 1 == max_steps and not terminated)
        rows.append((xy, action, float(reward), nxt, bool(terminated), truncated))
        xy = nxt
        if terminated or truncated:
            break
    n = len(rows)
    batch = Transitions(np.array([r[0] for r in rows]).reshape(n, p, 2), np.array([r[1] for r in rows], np.int64),
                        np.array([r[2] for r in rows], float), np.array([r[3] for r in rows]).reshape(n, p, 2),
                        np.array([r[4] for r in rows], bool), np.array([r[5] for r in rows], bool),
                        np.broadcast_to(goal, (n, p, 2)).copy())
    return batch, success


def evaluate(env: Any, policy: Callable[[np.ndarray], int], task: Task, rollouts: int, max_steps: int,
             seed: int) -> EvaluationResult:
    """``rollouts`` episodes of ``policy`` from reset seeds ``seed, seed+1, ...``; per-rollout results."""
    success = np.zeros(rollouts, bool)
    steps = np.zeros(rollouts, np.int64)
    ret60 = np.zeros(rollouts)
    off = np.zeros(rollouts, bool)
    for i in range(rollouts):
        batch, ok = rollout(env, policy, task, max_steps, seed=seed + i)
        success[i], steps[i] = ok, len(batch)
        ret60[i] = batch.reward[:60].sum()
        off[i] = bool(batch.terminal[-1]) and not ok if len(batch) else False
    return EvaluationResult(success, steps, ret60, off)


@dataclass
class TrainingResult:
    """What :func:`train` returns: the learner (its greedy policy is ``learner.act(xy, explore=False)``), the
    per-episode log and the greedy-evaluation checkpoints (episode -> summary dict)."""

    learner: Learner
    log: list[EpisodeRecord] = field(default_factory=list)
    checkpoints: dict[int, dict[str, Any]] = field(default_factory=dict)
    q_snapshots: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)


def train(env: Any, task: Task, config: Config, episodes: int, seed: int, max_steps: int = 110,
          eval_env: Any = None, eval_every: int = 5, eval_rollouts: int = 10, eval_max_steps: int = 300,
          snapshot_episodes: tuple[int, ...] = (), progress: bool = False) -> TrainingResult:
    """Learn a policy from ``episodes`` episodes of interaction with ``env``.

    Parameters
    ----------
    env : gymnasium.Env
        The training environment (e.g. ``start_mode="box"``). Only ``reset``, ``step`` and the spaces are used.
    task : Task
        Targets, tolerance and plate size (see :meth:`Task.from_env`).
    config : PaperConfig or NFQConfig
        The algorithm and its hyper-parameters.
    episodes : int
    seed : int
        Seeds the learner (torch and numpy) and the environment (first ``reset``).
    max_steps : int
        Step limit per training episode (the environment's own limit applies too).
    eval_env : gymnasium.Env, optional
        Environment of the greedy-evaluation rollouts (e.g. the fixed start); none when omitted.
    eval_every, eval_rollouts, eval_max_steps : int
        Evaluate the greedy policy every ``eval_every`` episodes (and after the last one).
    snapshot_episodes : tuple of int
        Episodes after which a copy of the weights is kept (for the report's Q maps).
    progress : bool
        Show a tqdm progress bar on stderr.
    """
    from tqdm import tqdm

    n_notes = int(env.action_space.n)
    learner = make_learner(task, n_notes, config, seed)
    result = TrainingResult(learner)
    probes = _probe_states(task)
    q_before = learner.q_values(probes)
    env_seed = int(np.random.default_rng(seed).integers(2**31))
    bar = tqdm(range(1, episodes + 1), desc=f"train {config.algo}", disable=None if progress else True,
               unit="episode")
    for episode in bar:
        eps = learner.exploration()
        batch, success = rollout(env, lambda xy: learner.act(xy, explore=True), task, max_steps,
                                 seed=env_seed if episode == 1 else None)
        learner.add_episode(batch)
        q_after = learner.q_values(probes)
        delta_q = float(np.sqrt(np.mean((q_after - q_before) ** 2)))
        q_before = q_after
        result.log.append(EpisodeRecord(episode, float(batch.reward.sum()), len(batch), success,
                                        len(learner.data), delta_q, eps))
        if episode in snapshot_episodes:
            result.q_snapshots[episode] = learner.state_dict()
        if eval_env is not None and (episode % eval_every == 0 or episode == episodes):
            ev = evaluate(eval_env, lambda xy: learner.act(xy, explore=False), task, eval_rollouts,
                          eval_max_steps, seed=seed * 1000 + 7)
            result.checkpoints[episode] = ev.summary()
            bar.set_postfix(success=f"{result.checkpoints[episode]['success_rate']:.2f}")
    return result


def config_to_dict(config: Config) -> dict[str, Any]:
    """JSON-ready form of a configuration (``hidden`` as a list)."""
    d = asdict(config)
    if "hidden" in d and isinstance(d["hidden"], tuple):
        d["hidden"] = list(d["hidden"])
    return d
