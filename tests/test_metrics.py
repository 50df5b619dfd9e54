"""Metric sign conventions against hand-computed cases (docs/METHOD.md §2)."""

import math

import torch

from trajrobust.metrics import constant_velocity, directions, lateral, longitudinal, multimodal, per_scenario


def _truth_east(t=5):
    fut = torch.tensor([[[float(k + 1), 0.0] for k in range(t)]])  # driving +x from the origin
    return directions(fut, torch.zeros(1, 2), torch.tensor([0.0]))


def test_prediction_right_of_truth_is_positive_lateral():
    truth = _truth_east()
    pred = truth.fut.clone()
    pred[..., 1] -= 1.0  # 1 m to the right of travel along +x is -y
    assert torch.allclose(lateral(pred, truth), torch.tensor([1.0], dtype=torch.float64).float())
    assert torch.allclose(longitudinal(pred, truth), torch.tensor([0.0]))


def test_prediction_ahead_is_positive_longitudinal():
    truth = _truth_east()
    pred = truth.fut.clone()
    pred[..., 0] += 2.0
    assert math.isclose(float(longitudinal(pred, truth)), 2.0, rel_tol=1e-6)
    assert abs(float(lateral(pred, truth))) < 1e-6


def test_direction_uses_backward_difference_and_turns():
    # north-bound after the first step: directions follow each backward difference
    fut = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [1.0, 2.0]]])
    truth = directions(fut, torch.zeros(1, 2), torch.tensor([float("nan")]))
    assert torch.allclose(truth.u[0], torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]]))
    # right of north is +x
    assert torch.allclose(truth.n[0, 1], torch.tensor([1.0, 0.0]))


def test_stationary_steps_reuse_previous_direction_and_heading():
    fut = torch.zeros(1, 4, 2)  # never moves
    truth = directions(fut, torch.zeros(1, 2), torch.tensor([math.pi / 2]))
    assert bool(truth.dir_valid[0])
    assert torch.allclose(truth.u[0], torch.tensor([[0.0, 1.0]] * 4), atol=1e-6)
    none = directions(fut, torch.zeros(1, 2), torch.tensor([float("nan")]))
    assert not bool(none.dir_valid[0])
    m = per_scenario(fut, fut[:, None], none)
    assert math.isnan(float(m["lateral"][0])) and float(m["ade"][0]) == 0.0


def test_multimodal_picks_best_mode_and_miss():
    fut = torch.zeros(1, 3, 2)
    traj = torch.stack([torch.full((3, 2), 5.0), torch.full((3, 2), 0.5)])[None]
    mm = multimodal(traj, fut)
    assert math.isclose(float(mm["min_fde"]), math.hypot(0.5, 0.5), rel_tol=1e-6)
    assert float(mm["miss"]) == 0.0


def test_constant_velocity_uses_last_half_second():
    hist = torch.stack([torch.arange(20.0), torch.zeros(20)], -1)[None] * 0.1 * 10  # 10 m/s along x at 10 Hz
    cv = constant_velocity(hist, 3, torch.tensor([0.1]))
    assert torch.allclose(cv[0, :, 0], hist[0, -1, 0] + torch.tensor([1.0, 2.0, 3.0]))
