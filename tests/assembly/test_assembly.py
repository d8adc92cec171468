"""Programmable assembly: shapes, the assignment, the Kabsch alignment, the 16-rotation rule and the published
controller (AcoShapeController), checked against the description of Kopitca, Latifi and Zhou (2021)."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from chladni_models.assembly import (
    AcoShapeController,
    aligned_cost,
    assign,
    builtin_mask,
    drop_strays,
    feasible_rotations,
    kabsch,
    read_points_csv,
    rollout_assembly,
    rotation_matrix,
    target_points,
)
from chladni_models.assembly.shapes import _relaxed_pixels
from chladni_models.core.errors import InputError
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.env import SimulatedRig
from chladni_models.simulation.simulator import Simulator

ANGLES = 2.0 * np.pi * np.arange(16) / 16


def square_outline_points(side_mm: float = 10.0, per_side: int = 4) -> np.ndarray:
    """Points evenly along a square's outline, centred at the origin: exactly 4-fold symmetric."""
    s = np.linspace(-0.5, 0.5, per_side + 1)[:-1] * side_mm
    h = side_mm / 2
    sides = [np.column_stack([s, np.full_like(s, -h)]), np.column_stack([np.full_like(s, h), s]),
             np.column_stack([-s, np.full_like(s, h)]), np.column_stack([np.full_like(s, -h), -s])]
    return np.concatenate(sides)


def left_push_model() -> PlateModel:
    """3 notes without noise: 0 pushes particles left of x = 20 mm by +1 mm in x, 1 by -1 mm, 2 does nothing.

    The push fades to 0 at x = 25 mm (bilinear between nodes 5 mm apart). A push of every particle alike would be
    absorbed by the free placement of the shape, so it is the left part of the plate that moves.
    """
    xs = np.linspace(0.0, 50.0, 11)
    shape = (3, 11, 11)
    left = np.broadcast_to((xs <= 20.0).astype(float), (11, 11))
    dx = np.stack([left, -left, np.zeros((11, 11))])
    zero = np.zeros(shape)
    return PlateModel(xs, xs, dx, zero, zero, zero)


def uniform_model() -> PlateModel:
    """3 notes without noise: +1 mm in x everywhere, -1 mm, nothing: no note can change a shape's fit."""
    xs = np.linspace(0.0, 50.0, 11)
    shape = (3, 11, 11)
    dx = np.ones(shape) * np.array([1.0, -1.0, 0.0])[:, None, None]
    zero = np.zeros(shape)
    return PlateModel(xs, xs, dx, zero, zero, zero)


def grid_targets(n: int = 5, spacing_mm: float = 2.0) -> np.ndarray:
    g = (np.arange(n) - (n - 1) / 2) * spacing_mm
    return np.array([(x, y) for y in g for x in g])


# ---------------------------------------------------------------- assignment
def test_assignment_recovers_a_hand_made_permutation():
    targets = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0], [5.0, 20.0]])
    perm = np.array([3, 0, 4, 1, 2])
    particles = targets[perm] + np.array([0.3, -0.2])
    assert np.array_equal(assign(particles, targets), perm)


def test_assignment_is_optimal_against_brute_force_and_allows_spare_targets():
    rng = np.random.default_rng(3)
    for _ in range(5):
        particles, targets = rng.uniform(0, 10, (6, 2)), rng.uniform(0, 10, (6, 2))
        got = assign(particles, targets)
        cost = np.sum((particles - targets[got]) ** 2)
        brute = min(np.sum((particles - targets[list(p)]) ** 2) for p in itertools.permutations(range(6)))
        assert cost == pytest.approx(brute, rel=1e-12)
        assert len(set(got)) == 6
    spare = assign(np.array([[0.0, 0.0], [9.0, 9.0]]), np.array([[9.0, 8.0], [5.0, 5.0], [0.0, 1.0]]))
    assert spare.tolist() == [2, 0]
    with pytest.raises(ValueError, match="at least as many targets"):
        assign(np.zeros((3, 2)), np.zeros((2, 2)))


# ---------------------------------------------------------------- Kabsch
@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 90.0, 179.0, -135.0])
def test_kabsch_recovers_known_rotations_and_translations_exactly(angle_deg):
    rng = np.random.default_rng(1)
    source = rng.uniform(-5, 5, (12, 2))
    r_true = rotation_matrix(np.deg2rad(angle_deg))
    t_true = np.array([23.5, -7.25])
    rotation, translation = kabsch(source, source @ r_true.T + t_true)
    assert np.allclose(rotation, r_true, rtol=0, atol=1e-12)
    assert np.allclose(translation, t_true, rtol=0, atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    source = rng.uniform(-5, 5, (10, 2))
    mirrored = source * np.array([-1.0, 1.0])  # the best fit would be a reflection; Kabsch must stay proper
    rotation, _ = kabsch(source, mirrored)
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)
    batch_r, batch_t = kabsch(np.stack([source, source]), np.stack([mirrored, source + 1.0]))
    assert batch_r.shape == (2, 2, 2) and np.allclose(np.linalg.det(batch_r), 1.0)
    assert np.allclose(batch_r[1], np.eye(2), atol=1e-12) and np.allclose(batch_t[1], 1.0, atol=1e-12)


def test_aligned_cost_places_rotated_targets_on_the_particles():
    targets = target_points("letter_l", 20, 10.0, rng=0)
    particles = targets @ rotation_matrix(np.deg2rad(67.5)).T + np.array([30.0, 20.0])
    placement = aligned_cost(particles, targets, np.deg2rad(67.5))
    assert placement.cost_mm2 < 1e-20
    assert np.array_equal(placement.assignment, np.arange(20))
    assert np.allclose(placement.placed_mm, particles, atol=1e-10)
    assert placement.angle_rad == pytest.approx(np.deg2rad(67.5), abs=1e-12)


# ---------------------------------------------------------------- the 16-rotation rule
def test_a_square_of_points_keeps_its_4_symmetric_rotations():
    targets = square_outline_points()
    noise = np.random.default_rng(0).normal(0, 0.05, targets.shape)
    particles = targets @ rotation_matrix(np.pi / 4).T + np.array([25.0, 25.0]) + noise
    kept = feasible_rotations(particles, targets)
    assert len(kept) == 4
    assert sorted(round(np.rad2deg(p.rotation_rad) % 90, 6) for p in kept) == [45.0] * 4


def test_an_asymmetric_l_keeps_one_rotation():
    targets = target_points("letter_l", 30, 10.0, rng=1)
    noise = np.random.default_rng(0).normal(0, 0.05, targets.shape)
    particles = targets @ rotation_matrix(np.pi / 4).T + np.array([25.0, 25.0]) + noise
    kept = feasible_rotations(particles, targets)
    assert len(kept) == 1
    assert kept[0].rotation_rad == pytest.approx(np.pi / 4)


def test_the_rule_keeps_exactly_the_costs_within_the_tolerance_boundary_included():
    targets = target_points("letter_l", 12, 10.0, rng=0)
    particles = targets @ rotation_matrix(0.3).T + np.random.default_rng(4).normal(0, 0.4, targets.shape)
    costs = np.sort([aligned_cost(particles, targets, a).cost_mm2 for a in ANGLES])
    best, second = costs[0], costs[np.argmax(costs > costs[0])]
    assert second > best
    ratio = second / best - 1.0  # the tolerance at which the second placement sits on the boundary
    assert len(feasible_rotations(particles, targets, tolerance=ratio)) == int(np.sum(costs <= best * (1 + ratio)))
    assert len(feasible_rotations(particles, targets, tolerance=ratio * (1 - 1e-9))) == \
        int(np.sum(costs == best))


def test_the_boundary_of_5_percent_on_a_hand_computed_case():
    # Two particles and three targets in a row: with the targets unturned (0 rad) the particles pair with the
    # targets at 0 and 1 mm; the cost is fixed by the pair's lengths after Kabsch: (d - 1)^2 / 2 for a pair d
    # apart matched to targets 1 apart, and (d - 2)^2 / 2 when matched to the outer targets 2 apart.
    targets = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    d = 1.5
    particles = np.array([[10.0, 10.0], [10.0 + d, 10.0]])
    c_near, c_far = (d - 1) ** 2 / 2, (d - 2) ** 2 / 2
    assert c_near == c_far  # d = 1.5 sits midway: both pairings cost 0.125 mm^2
    costs = [aligned_cost(particles, targets, a).cost_mm2 for a in ANGLES]
    assert min(costs) == pytest.approx(0.125, abs=1e-12)
    # Nudge d so the far pairing costs 5 % more than the near one: (d - 2)^2 = 1.05 (d - 1)^2.
    d = (2 + np.sqrt(1.05)) / (1 + np.sqrt(1.05))
    particles = np.array([[10.0, 10.0], [10.0 + d, 10.0]])
    costs = np.array([aligned_cost(particles, targets, a).cost_mm2 for a in ANGLES])
    near = (d - 1) ** 2 / 2
    assert costs.min() == pytest.approx(near, rel=1e-9)
    assert set(np.round(costs / near, 6)) <= {1.0, 1.05}
    kept = feasible_rotations(particles, targets, tolerance=0.05 + 1e-9)
    assert len(kept) == int(np.sum(costs <= near * (1.05 + 1e-9))) and len(kept) > int(np.sum(costs < near * 1.01))
    assert len(feasible_rotations(particles, targets, tolerance=0.05 - 1e-6)) == int(np.sum(costs < near * 1.01))


# ---------------------------------------------------------------- the note choice and the drop rule
def test_it_plays_the_note_that_pulls_stragglers_left_of_the_shape_in():
    targets = grid_targets()
    particles = targets + np.array([30.0, 25.0])
    particles[particles[:, 0] == 26.0, 0] = 19.0  # the left column lags 7 mm behind, where note 0 pushes it +x
    controller = AcoShapeController(model=left_push_model(), targets_mm=targets, drop_factor=np.inf)
    assert controller.act(particles, np.random.default_rng(0)) == 0
    costs = controller.predicted_costs(particles, controller.last_placements)
    assert costs[0, 0] < controller.last_cost_mm2 < costs[0, 1]
    assert costs[0, 2] == pytest.approx(controller.last_cost_mm2, rel=1e-12)


def test_a_random_note_from_the_rng_when_no_note_helps():
    targets = grid_targets()
    particles = targets + np.array([25.0, 25.0])
    notes = []
    for seed in range(8):
        controller = AcoShapeController(model=uniform_model(), targets_mm=targets)
        a = controller.act(particles, np.random.default_rng(seed))
        b = AcoShapeController(model=uniform_model(), targets_mm=targets).act(particles, np.random.default_rng(seed))
        assert a == b == int(np.random.default_rng(seed).integers(3))
        notes.append(a)
    assert len(set(notes)) > 1


def test_drop_strays_flags_particles_beyond_the_factor_of_the_mean_distance():
    placed = grid_targets()
    particles = placed + 0.1
    particles[7] += np.array([8.0, 0.0])
    strays = drop_strays(particles, placed, 6.0)
    assert strays.tolist() == [i == 7 for i in range(25)]
    assert not drop_strays(particles, placed, 7.0 * 25).any()


def test_the_controller_drops_a_stray_and_re_places_fewer_targets():
    targets = target_points("ring", 25, 10.0, rng=0)
    particles = targets + np.array([25.0, 25.0]) + np.random.default_rng(0).normal(0, 0.05, targets.shape)
    particles[3] = [45.0, 45.0]
    controller = AcoShapeController(model=uniform_model(), targets_mm=targets, shape="ring", size_mm=10.0)
    controller.act(particles, np.random.default_rng(0))
    assert controller.dropped.tolist() == [i == 3 for i in range(25)]
    assert controller.targets_mm.shape == (24, 2)
    # The 24 re-placed targets (a ring of about 1 mm spacing) fit the remaining particles to under 1 mm rms.
    assert np.sqrt(controller.last_cost_mm2 / 24) < 1.0


# ---------------------------------------------------------------- shapes
@pytest.mark.parametrize("name", ["letter_l", "letter_z", "ring", "square_outline"])
def test_target_points_lie_inside_the_shape_and_repeat_for_a_seed(name):
    mask = builtin_mask(name)
    points = target_points(mask, 40, 20.0, rng=5)
    assert points.shape == (40, 2)
    assert np.allclose(points.mean(0), 0.0, atol=1e-12)
    assert np.array_equal(points, target_points(name, 40, 20.0, rng=5))
    assert not np.array_equal(points, target_points(name, 40, 20.0, rng=6))
    # The points are distinct pixel centres of the mask, centred and scaled to 20 mm over the mask's extent.
    rows, cols = np.nonzero(mask)
    pixels = np.column_stack([cols + 0.5, rows + 0.5])
    chosen = _relaxed_pixels(pixels, 40, np.random.default_rng(5))
    inside = {tuple(p) for p in pixels}
    assert all(tuple(p) in inside for p in chosen) and len({tuple(p) for p in chosen}) == 40
    scale = 20.0 / (max(np.ptp(cols), np.ptp(rows)) + 1)
    assert np.allclose(points, (chosen - chosen.mean(0)) * scale, atol=1e-12)
    # Spread evenly: the nearest-neighbour distances vary little around their mean.
    d = np.sort(np.hypot(*(points[:, None] - points[None]).transpose(2, 0, 1)), axis=1)[:, 1]
    assert d.std() / d.mean() < 0.35


def test_as_many_points_as_pixels_takes_every_pixel_once():
    points = target_points(np.eye(6, dtype=bool), 6, 6.0, rng=0)
    assert np.allclose(np.sort(points[:, 0]), np.arange(6) - 2.5)
    assert np.allclose(points[:, 0], points[:, 1])  # the diagonal: x = y in image axes


def test_target_points_refuse_bad_requests():
    with pytest.raises(ValueError, match="empty"):
        target_points(np.zeros((10, 10), bool), 5, 10.0)
    with pytest.raises(ValueError, match="at least 1"):
        target_points("ring", 0, 10.0)
    with pytest.raises(ValueError, match="only"):
        target_points(np.eye(4, dtype=bool), 5, 10.0)
    with pytest.raises(ValueError, match="unknown shape"):
        builtin_mask("letter_q")


def test_png_round_trip_and_unreadable_files_name_the_file(tmp_path):
    mask = builtin_mask("letter_z", 60)
    path = tmp_path / "z.png"
    assert cv2.imwrite(str(path), mask.astype(np.uint8) * 255)
    assert np.array_equal(target_points(path, 30, 15.0, rng=2), target_points(mask, 30, 15.0, rng=2))
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(InputError, match="broken.png"):
        target_points(bad, 5, 10.0)
    with pytest.raises(InputError, match="missing.png"):
        target_points(tmp_path / "missing.png", 5, 10.0)


def test_csv_points_scale_and_subset(tmp_path):
    path = tmp_path / "shape.csv"
    path.write_text("x_mm,y_mm\n0,0\n4,0\n4,2\n0,2\n2,1\n")
    assert read_points_csv(path).shape == (5, 2)
    points = target_points(path, 5, 8.0, rng=0)
    assert np.allclose(np.ptp(points, 0), [8.0, 4.0]) and np.allclose(points.mean(0), 0.0)
    subset = target_points(path, 3, None, rng=0)
    # A subset of the file's points at its own scale: one shift puts every chosen point on a point of the file.
    file_points = read_points_csv(path)
    assert subset.shape == (3, 2) and any(
        all(np.isclose(file_points, q).all(1).any() for q in subset + (p - subset[0])) for p in file_points)
    assert np.array_equal(subset, target_points(path, 3, None, rng=0))
    (tmp_path / "bad.csv").write_text("x,y\n1,2\n")
    with pytest.raises(InputError, match="bad.csv.*x_mm"):
        target_points(tmp_path / "bad.csv", 1, None)


# ---------------------------------------------------------------- rollout
def test_a_short_rollout_on_a_hand_made_field_lowers_the_cost():
    targets = grid_targets()
    start = targets + np.array([30.0, 25.0])
    start[start[:, 0] == 26.0, 0] = 16.0
    model = left_push_model()
    controller = AcoShapeController(model=model, targets_mm=targets, drop_factor=np.inf)
    plate = SimulatedRig(Simulator(model, noise="none"))
    plate.reset(start, np.random.default_rng(0))
    result = rollout_assembly(plate, controller, start, 6, np.random.default_rng(0))
    assert result.positions_mm.shape == (7, 25, 2) and result.notes.shape == (6,) and result.cost_mm2.shape == (7,)
    assert result.notes[:4].tolist() == [0, 0, 0, 0]  # the lagging column is left of x = 20 for four plays
    assert np.all(np.diff(result.cost_mm2[:5]) < 0)
    assert result.cost_mm2[-1] < 0.5 * result.cost_mm2[0]
    assert not result.dropped.any() and not result.off_plate.any()


def test_on_a_rig_a_particle_leaves_the_shape_when_reported_off_for_plays_in_a_row():
    from chladni_models.core.task import RIG_LOST_PLAYS

    # Per play: which of 3 particles the rig reports off (lost by its tracker, or seen off the plate).
    script = [[0, 1, 0], [0, 0, 0], [0, 1, 1], [0, 1, 1], [0, 1, 1]]

    class FakeRig:
        """The plate seam of a camera rig: each play's positions and off flags from the script."""

        def __init__(self):
            self.plays = 0

        def play(self, note):
            off = np.array(script[self.plays], bool)
            self.plays += 1
            return start + 0.25 * self.plays, off

    targets = np.array([[20.0, 20.0], [21.0, 20.0], [22.0, 20.0]])
    start = targets + 1.0
    controller = AcoShapeController(model=left_push_model(), targets_mm=targets, drop_factor=1e6)
    result = rollout_assembly(FakeRig(), controller, start, len(script), np.random.default_rng(0),
                              gone_after=RIG_LOST_PLAYS)
    assert RIG_LOST_PLAYS == 3
    # Off for one play and found again: stays; off for 3 plays in a row: leaves, at its last position before.
    assert result.lost_mask[1:].tolist() == [[False, False, False]] * 4 + [[False, True, True]]
    assert result.off_plate.tolist() == [False, True, True]
    assert np.allclose(result.positions_mm[-1], start + np.array([[1.25], [1.0], [1.0]]))
