"""The project's assembly planner and what it is measured with: the closed-form Kabsch cost, the ICP refinement,
the best placement, the lookahead that sees what one play cannot, and the rollout and run measures."""

from __future__ import annotations

import numpy as np
import pytest

from chladni_models.assembly import (
    AcoShapeController,
    AssemblyPlanner,
    assembly_frame,
    assembly_summary,
    best_placement,
    feasible_rotations,
    kabsch_cost,
    kabsch_fit,
    refine_placement,
    rollout_assembly,
    rotation_matrix,
    run_assembly,
    target_points,
    uniform_start,
)
from chladni_models.plates.model import PlateModel
from chladni_models.plates.reference import reference_plate
from chladni_models.simulation.env import SimulatedRig
from chladni_models.simulation.simulator import Simulator


def still_model(n_notes: int = 3) -> PlateModel:
    xs = np.linspace(0.0, 50.0, 11)
    zero = np.zeros((n_notes, 11, 11))
    return PlateModel(xs, xs, zero, zero, zero, zero)


class LockSimulator(Simulator):
    """Three notes of a hand-made plate, a combination lock for particle 0 (the others never move):

    - note 0 nudges particle 0 by +0.5 mm in y (alone it only adds to the cost);
    - note 1 moves particle 0 by +2 mm in x, but only once it is 0.25 mm below its start row (after note 0);
    - note 2 does nothing.
    """

    def __init__(self, start_y_mm: float) -> None:
        super().__init__(still_model(), noise="none", dtype=np.float64)
        self.start_y_mm = start_y_mm

    def expected_positions(self, xy_mm, notes):
        xy = np.array(xy_mm, dtype=float)
        k = np.broadcast_to(np.asarray(notes), xy.shape[:-2])
        p0 = xy[..., 0, :]
        unlocked = p0[..., 1] > self.start_y_mm + 0.25
        p0[..., 1] += np.where(k == 0, 0.5, 0.0)
        p0[..., 0] += np.where((k == 1) & unlocked, 2.0, 0.0)
        return xy, np.zeros(xy.shape[:-1], dtype=bool)

    def noise_std(self, xy_mm, notes):
        return np.zeros(np.shape(xy_mm))


def lock_case() -> tuple[np.ndarray, np.ndarray]:
    g = (np.arange(4) - 1.5) * 3.0
    targets = np.array([(x, y) for y in g for x in g])
    particles = targets + np.array([25.0, 25.0])
    particles[0, 0] -= 2.0  # particle 0 lags 2 mm behind in x, the others sit on their targets
    return targets, particles


# ---------------------------------------------------------------- the cost and the placement
def test_the_closed_form_kabsch_cost_equals_the_fitted_one_on_stacks():
    rng = np.random.default_rng(0)
    source = rng.uniform(-5, 5, (9, 2))
    dest = rng.uniform(0, 50, (3, 4, 9, 2))
    _, fitted, _ = kabsch_fit(np.broadcast_to(source, dest.shape), dest)
    assert np.allclose(kabsch_cost(source, dest), fitted, rtol=1e-10, atol=1e-9)
    exact = source @ rotation_matrix(1.1).T + np.array([20.0, 30.0])
    assert kabsch_cost(source, exact[None])[0] == pytest.approx(0.0, abs=1e-9)


def test_refinement_recovers_the_assignment_of_a_shuffled_shape_and_never_costs_more():
    targets = target_points("letter_l", 30, 12.0, rng=0)
    particles = targets @ rotation_matrix(0.4).T + np.array([25.0, 20.0])
    particles += np.random.default_rng(1).normal(0, 0.05, particles.shape)
    shuffled = np.arange(30)
    shuffled[:6] = shuffled[:6][::-1]  # six particles paired with the wrong targets
    before = kabsch_fit(targets[shuffled], particles)[1]
    refined = refine_placement(particles, targets, shuffled)
    assert refined.cost_mm2 < before
    assert np.array_equal(refined.assignment, np.arange(30))
    assert refine_placement(particles, targets, np.arange(30)).cost_mm2 == pytest.approx(refined.cost_mm2)


def test_the_best_placement_is_no_worse_than_the_16_rotations_or_the_previous_assignment():
    rng = np.random.default_rng(2)
    targets = target_points("ring", 20, 10.0, rng=0)
    particles = rng.uniform(15, 35, (20, 2))
    searched = feasible_rotations(particles, targets)[0].cost_mm2
    previous = rng.permutation(20)
    best = best_placement(particles, targets, previous)
    assert best.cost_mm2 <= searched + 1e-12
    assert best.cost_mm2 <= refine_placement(particles, targets, previous).cost_mm2 + 1e-12
    with pytest.raises(ValueError, match="n_rotations"):
        best_placement(particles, targets, None, n_rotations=0)


# ---------------------------------------------------------------- the lookahead
def test_the_lookahead_opens_a_lock_that_one_play_cannot_see():
    targets, particles = lock_case()
    simulator = LockSimulator(particles[0, 1])
    planner = AssemblyPlanner(model=simulator, targets_mm=targets, depth=2, beam=3, repeats=(), noise_weight=0.0)
    assert planner.act(particles, np.random.default_rng(0)) == 0
    scores = planner.scores(particles, planner.last_placement)
    assert scores[0] < planner.last_cost_mm2 and scores[1] == scores[2] == pytest.approx(planner.last_cost_mm2)
    # Playing on: note 1 next, and the lagging particle is home (cost: the 0.5 mm nudge in y only).
    moved, _ = simulator.expected_positions(particles, 0)
    assert planner.act(moved, np.random.default_rng(0)) == 1
    # The published one-play look sees no note that helps: it falls back on a random note from its generator.
    seen = {AcoShapeController(model=simulator, targets_mm=targets, drop_factor=np.inf).act(
        particles, np.random.default_rng(seed)) for seed in range(12)}
    assert seen == {0, 1, 2}


def test_the_one_play_planner_sees_no_lock_either_and_then_holds_or_plays_a_random_note():
    targets, particles = lock_case()
    options = {"depth": 1, "beam": 1, "repeats": (), "noise_weight": 0.0, "escape_samples": 0}
    simulator = LockSimulator(particles[0, 1])
    randomly = AssemblyPlanner(model=simulator, targets_mm=targets, hold=False, **options)
    assert {randomly.act(particles, np.random.default_rng(seed)) for seed in range(12)} == {0, 1, 2}
    # Holding: the least harm, a note that leaves the cost as it is (1 and 2 tie; the lower index), never note 0.
    holding = AssemblyPlanner(model=simulator, targets_mm=targets, hold=True, **options)
    assert {holding.act(particles, np.random.default_rng(seed)) for seed in range(12)} == {1}


def test_the_escape_search_finds_the_combination_when_the_lookahead_is_one_play():
    targets, particles = lock_case()
    planner = AssemblyPlanner(model=LockSimulator(particles[0, 1]), targets_mm=targets, depth=1, beam=1, repeats=(),
                              noise_weight=0.0, escape_samples=32, escape_random=1, escape_greedy=1)
    assert planner.act(particles, np.random.default_rng(0)) == 0
    assert planner._plan == [1]  # committed to the rest of the escape


def test_repeats_find_a_note_that_pays_off_only_after_several_plays_of_it():
    class Slow(LockSimulator):
        """Note 0 moves particle 0 0.2 mm further back in x per play until it is more than 0.5 mm behind its start
        (three plays); the fourth play of note 0 then moves it +2.6 mm, onto its target. Notes 1 and 2 do nothing."""

        def expected_positions(self, xy_mm, notes):
            xy = np.array(xy_mm, dtype=float)
            k = np.broadcast_to(np.asarray(notes), xy.shape[:-2])
            p0 = xy[..., 0, :]
            unlocked = p0[..., 0] < self.start_y_mm - 0.5  # here: the start's x
            p0[..., 0] += np.where(k == 0, np.where(unlocked, 2.6, -0.2), 0.0)
            return xy, np.zeros(xy.shape[:-1], dtype=bool)

    targets, particles = lock_case()
    options = {"depth": 2, "beam": 3, "noise_weight": 0.0, "escape_samples": 0}
    shallow = AssemblyPlanner(model=Slow(particles[0, 0]), targets_mm=targets, repeats=(), **options)
    scores = shallow.scores(particles, shallow.place(particles))
    assert np.all(scores >= shallow.last_cost_mm2 - 1e-9)  # two plays see only the way back
    repeated = AssemblyPlanner(model=Slow(particles[0, 0]), targets_mm=targets, repeats=(4,), **options)
    assert repeated.act(particles, np.random.default_rng(0)) == 0
    assert repeated.scores(particles, repeated.last_placement)[0] < 0.01 * repeated.last_cost_mm2


def test_the_noise_penalty_prefers_the_quiet_of_two_equal_notes():
    class Twin(LockSimulator):
        """Notes 0 and 1 both move particle 0 home (+2 mm in x); note 0's noise is large, note 1's small."""

        def expected_positions(self, xy_mm, notes):
            xy = np.array(xy_mm, dtype=float)
            k = np.broadcast_to(np.asarray(notes), xy.shape[:-2])
            xy[..., 0, 0] += np.where(k < 2, 2.0, 0.0)
            return xy, np.zeros(xy.shape[:-1], dtype=bool)

        def noise_std(self, xy_mm, notes):
            k = np.broadcast_to(np.asarray(notes), np.shape(xy_mm)[:-2])
            return np.broadcast_to(np.where(k == 0, 0.3, 0.01)[..., None, None], np.shape(xy_mm)).copy()

    targets, particles = lock_case()
    quiet = AssemblyPlanner(model=Twin(0.0), targets_mm=targets, depth=1, beam=1, repeats=(), noise_weight=1.0)
    assert quiet.act(particles, np.random.default_rng(0)) == 1
    blind = AssemblyPlanner(model=Twin(0.0), targets_mm=targets, depth=1, beam=1, repeats=(), noise_weight=0.0)
    assert blind.act(particles, np.random.default_rng(0)) == 0  # a tie broken by the lower index


def test_the_planner_refuses_bad_options():
    targets, _ = lock_case()
    for bad in ({"depth": 0}, {"beam": 0}, {"search_every": 0}, {"repeats": (0,)}, {"noise_weight": -1.0}):
        with pytest.raises(ValueError):
            AssemblyPlanner(model=still_model(), targets_mm=targets, **bad)


# ---------------------------------------------------------------- rollouts and runs
@pytest.fixture(scope="module")
def small_plate() -> PlateModel:
    return reference_plate(1, grid=21, n_notes=12)


def test_the_planner_keeps_a_stray_in_the_shape_where_the_baseline_drops_it(small_plate):
    targets = target_points("ring", 25, 10.0, rng=0)
    start = targets + np.array([25.0, 25.0]) + np.random.default_rng(0).normal(0, 0.05, targets.shape)
    start[0] = [45.0, 45.0]
    planner = AssemblyPlanner(model=small_plate, targets_mm=targets)
    baseline = AcoShapeController(model=small_plate, targets_mm=targets, shape="ring", size_mm=10.0)
    for controller in (planner, baseline):
        plate = SimulatedRig(Simulator(small_plate))
        plate.reset(start, np.random.default_rng(0))
        rollout_assembly(plate, controller, start, 3, np.random.default_rng(0))
    assert not planner.dropped.any()
    assert baseline.dropped[0]


def test_a_run_repeats_for_a_seed_and_both_controllers_start_alike(small_plate):
    a = run_assembly(small_plate, "letter_z", 8, controller="planner", max_plays=6, seed=3)
    b = run_assembly(small_plate, "letter_z", 8, controller="planner", max_plays=6, seed=3)
    c = run_assembly(small_plate, "letter_z", 8, controller="acoshape", max_plays=6, seed=3)
    assert np.array_equal(a.result.positions_mm, b.result.positions_mm)
    assert np.array_equal(a.result.notes, b.result.notes)
    assert np.array_equal(a.result.positions_mm[0], c.result.positions_mm[0])
    start = a.result.positions_mm[0]
    assert np.all((start >= 5.0) & (start <= 45.0))  # the inner 80 % of a 50 mm plate
    other = run_assembly(small_plate, "letter_z", 8, controller="planner", max_plays=6, seed=4)
    assert not np.array_equal(other.result.positions_mm[0], start)


def test_the_measured_cost_is_the_aligned_cost_of_the_recorded_targets(small_plate):
    run = run_assembly(small_plate, "ring", 10, controller="planner", max_plays=5, seed=0)
    r = run.result
    for t in range(6):
        kept = r.in_shape_mask[t]
        assert np.sum((r.positions_mm[t][kept] - r.placed_mm[t][kept]) ** 2) == pytest.approx(r.cost_mm2[t])
        # No placement of the 16-rotation search does better than what is recorded.
        assert r.cost_mm2[t] <= feasible_rotations(r.positions_mm[t][kept], run.targets_mm)[0].cost_mm2 + 1e-9
    summary = assembly_summary(run)
    assert summary["final_rms_mm"] == pytest.approx(np.sqrt(r.cost_mm2[-1] / 10))
    assert summary["plays"] == 5 and summary["dropped"] == 0
    frame = assembly_frame(r)
    assert len(frame) == 6 * 10 and frame["note"].iloc[-1] == -1
    assert np.array_equal(frame.loc[frame["play"] == 5, ["x_mm", "y_mm"]].to_numpy(), r.positions_mm[5])


def test_plays_to_counts_from_the_start():
    from chladni_models.assembly import AssemblyResult

    cost = np.array([100.0, 30.0, 9.0, 4.0])  # 4 particles: RMS 5, 2.7, 1.5, 1 mm
    mask = np.ones((4, 4), dtype=bool)
    r = AssemblyResult(np.zeros((4, 4, 2)), np.zeros(3, int), cost, mask, ~mask, np.zeros((4, 4, 2)),
                       np.zeros(4, bool), np.zeros(4, bool), np.zeros(3), np.zeros(3))
    assert r.plays_to(1.0) == 3 and r.plays_to(5.0) == 0 and r.plays_to(0.5) is None


def test_uniform_starts_lie_in_the_inner_part_of_the_plate():
    xy = uniform_start(500, (50.0, 30.0), 0)
    assert xy.min(0).tolist() >= [5.0, 3.0] and xy.max(0).tolist() <= [45.0, 27.0]
    assert np.array_equal(xy, uniform_start(500, (50.0, 30.0), 0))


# ---------------------------------------------------------------- the first-order diagnostic
class MoveSimulator:
    """Notes that move given particles by given vectors wherever they are (``moves`` (K, P, 2) mm); the notes in
    ``off`` take every particle off the plate."""

    def __init__(self, moves: np.ndarray, off: tuple[int, ...] = ()) -> None:
        self.moves = np.asarray(moves, dtype=float)
        self.n_notes = self.moves.shape[0]
        self.off = off

    def expected_positions(self, xy_mm, notes):
        notes = np.asarray(notes)
        flags = np.broadcast_to(np.isin(notes, self.off)[:, None], np.shape(xy_mm)[:-1])
        return np.asarray(xy_mm, dtype=float) + self.moves[notes], flags.copy()


def scattered(p: int = 6) -> np.ndarray:
    return np.random.default_rng(4).uniform(10.0, 40.0, (p, 2))


def test_notes_that_only_translate_control_no_shape_direction():
    from chladni_models.assembly.planner import controllability

    xy = scattered()
    moves = np.broadcast_to(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])[:, None], (4, 6, 2))
    placed = xy + np.random.default_rng(5).normal(0.0, 1.0, xy.shape)
    c = controllability(MoveSimulator(moves), xy, placed)
    assert c.effective_rank == 0 and c.shape_dimensions == 9
    assert c.correctable_fraction == pytest.approx(0.0, abs=1e-9)


def test_a_note_per_particle_and_direction_corrects_any_error_over_the_full_rank():
    from chladni_models.assembly.planner import controllability

    xy = scattered()
    moves = np.zeros((24, 6, 2))
    for i in range(6):
        for j, v in enumerate(([0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1])):
            moves[4 * i + j, i] = v
    placed = xy + np.random.default_rng(6).normal(0.0, 1.0, xy.shape)
    c = controllability(MoveSimulator(moves), xy, placed)
    assert c.effective_rank == 9  # 2 P - 3: rotations and translations are the alignment's
    assert c.correctable_fraction == pytest.approx(1.0, abs=1e-9)
    assert c.plays > 0


def test_plays_only_add_so_the_opposite_error_is_not_correctable():
    from chladni_models.assembly.planner import controllability

    xy = scattered()
    moves = np.zeros((1, 6, 2))
    moves[0, 0] = [0.2, 0.0]  # one note, pushing particle 0 along +x
    behind = xy.copy()
    behind[0, 0] += 1.0  # its target lies ahead along +x: the note's direction
    ahead = xy.copy()
    ahead[0, 0] -= 1.0
    sim = MoveSimulator(moves)
    assert controllability(sim, xy, behind).correctable_fraction == pytest.approx(1.0, abs=1e-9)
    assert controllability(sim, xy, ahead).correctable_fraction == pytest.approx(0.0, abs=1e-9)
    # The same note taking particles off the plate is no help, and a pure translation is no error.
    assert controllability(MoveSimulator(moves, off=(0,)), xy, behind).correctable_fraction == 0.0
    assert controllability(sim, xy, xy + 3.0).correctable_fraction == 1.0
    with pytest.raises(ValueError, match="P >= 2"):
        controllability(sim, xy[:1], xy[:1])


def field_model(dx: np.ndarray, dy: np.ndarray) -> PlateModel:
    """A 50 mm plate on a 1 mm grid with the given mean displacements (n_notes, 51, 51) and no noise."""
    xs = np.linspace(0.0, 50.0, 51)
    zero = np.zeros_like(dx)
    return PlateModel(xs, xs, dx, dy, zero, zero)


def test_the_quiet_placement_is_where_no_mix_of_notes_deforms_the_shape():
    from chladni_models.assembly.planner import quiet_placement

    x = np.broadcast_to(np.linspace(0.0, 50.0, 51), (51, 51))
    y = x.T
    # Right of x = 30 mm both notes shear the plate (x moves with y): a deformation no rotation undoes; left of
    # it nothing moves.
    shear = np.where(x > 30.0, 0.02 * (y - 25.0), 0.0)
    sim = Simulator(field_model(np.stack([shear, 2.0 * shear]), np.zeros((2, 51, 51))), noise="none",
                    dtype=np.float64)
    targets = target_points("letter_l", 12, 10.0, np.random.default_rng(0))
    placed, drift = quiet_placement(sim, targets)
    assert drift == pytest.approx(0.0, abs=1e-12)
    assert placed[:, 0].max() <= 30.0 and placed.min() >= 3.0 - 1e-9
    # The placed shape is the shape: the same points up to a rotation and a translation.
    assert kabsch_cost(targets, placed[None])[0] == pytest.approx(0.0, abs=1e-9)
    # Sheared everywhere, every placement deforms: no mix of the two notes (both shear the same way) holds it.
    everywhere = Simulator(field_model(np.stack([0.02 * (y - 25.0), 0.04 * (y - 25.0)]), np.zeros((2, 51, 51))),
                           noise="none", dtype=np.float64)
    _, sheared = quiet_placement(everywhere, targets)
    assert sheared > 1e-3
    with pytest.raises(ValueError, match="at least 2"):
        quiet_placement(sim, targets[:1])
