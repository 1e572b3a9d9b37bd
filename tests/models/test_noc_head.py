import math

import pytest
import torch

from sufleca.errors import InputError
from sufleca.models.noc_head import (
    INF_SYMMETRY_STEPS,
    NOCHead,
    bin_centres,
    noc_expectation,
    noc_loss,
    rotate_noc_about_up,
    symmetric_noc_error,
    symmetry_order,
)


@pytest.mark.parametrize("label,k", [("__SYM_NONE", 1), ("NONE", 1), (None, 1), ("__SYM_ROTATE_UP_2", 2),
                                     ("rotate_up_4", 4), ("__SYM_ROTATE_UP_INF", INF_SYMMETRY_STEPS), (3, 3)])
def test_symmetry_order(label, k):
    assert symmetry_order(label) == k


@pytest.mark.parametrize("bad", ["ROTATE_LEFT_2", "SYM", 0, 1.5])
def test_symmetry_order_rejects(bad):
    with pytest.raises(InputError, match="symmetry"):
        symmetry_order(bad)


def test_head_shapes_and_dtype():
    head = NOCHead(16, n_bins=10, hidden=8)
    out = head(torch.randn(2, 16, 7, 5))
    assert out.shape == (2, 30, 7, 5) and out.dtype == torch.float32


def test_expectation_of_one_hot_is_bin_centre():
    m = 8
    bins = torch.tensor([0, 3, 7])  # x, y, z bins
    logits = torch.full((1, 3, m, 2, 2), -1e4)
    for a in range(3):
        logits[0, a, bins[a]] = 1e4
    pred = noc_expectation(logits.view(1, 3 * m, 2, 2), m)
    expected = bin_centres(m)[bins]
    assert pred.shape == (1, 3, 2, 2)
    torch.testing.assert_close(pred[0, :, 1, 0], expected)
    torch.testing.assert_close(bin_centres(4), torch.tensor([0.125, 0.375, 0.625, 0.875]))


def test_expectation_uniform_is_half():
    pred = noc_expectation(torch.zeros(1, 3 * 5, 1, 1), 5)
    torch.testing.assert_close(pred, torch.full((1, 3, 1, 1), 0.5))


def test_rotate_about_up():
    n = torch.tensor([[1.0, 0.2, 0.5]])
    r = rotate_noc_about_up(n, 4)
    assert r.shape == (4, 1, 3)
    torch.testing.assert_close(r[0], n)
    # +90 deg about +Y: x' = z, z' = -x (centred at 0.5)
    torch.testing.assert_close(r[1], torch.tensor([[0.5, 0.2, 0.0]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(r[2], torch.tensor([[0.0, 0.2, 0.5]]), atol=1e-6, rtol=0)


def _peaked_logits(target_bins: torch.Tensor, m: int) -> torch.Tensor:
    """(B,3,H,W) bin indices -> (B,3m,H,W) logits peaked at them."""
    B, _, H, W = target_bins.shape
    lg = torch.full((B, 3, m, H, W), -50.0)
    lg.scatter_(2, target_bins[:, :, None], 50.0)
    return lg.view(B, 3 * m, H, W)


def _problem(m=8, H=4, W=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    bins = torch.randint(0, m, (1, 3, H, W), generator=g)
    target = (bins.float() + 0.5) / m  # exactly at bin centres
    inst = torch.zeros(1, H, W, dtype=torch.long)
    return bins, target, inst


def test_loss_zero_at_exact_prediction_and_positive_otherwise():
    m = 8
    bins, target, inst = _problem(m)
    sym = torch.ones(1, 4, dtype=torch.long)
    L = noc_loss(_peaked_logits(bins, m), target, inst, sym_order=sym, n_bins=m)
    assert float(L.total) < 1e-6 and L.n_pixels == 16
    wrong = noc_loss(_peaked_logits((bins + 3) % m, m), target, inst, sym_order=sym, n_bins=m)
    assert float(wrong.total) > 10


def test_loss_ignores_unannotated_pixels():
    m = 8
    bins, target, inst = _problem(m)
    target[0, :, :2] = float("nan")  # top two rows unannotated
    logits = _peaked_logits(bins, m).requires_grad_(True)
    L = noc_loss(logits, target, inst, sym_order=torch.ones(1, 2, dtype=torch.long), n_bins=m)
    assert L.n_pixels == 8 and float(L.total.detach()) < 1e-6
    L.total.backward()
    assert torch.all(logits.grad[0, :, :2] == 0)
    # garbage logits on the NaN pixels change nothing
    lg2 = logits.detach().clone()
    lg2[0, :, :2] = torch.randn(3 * m, 2, 4) * 100
    L2 = noc_loss(lg2, target, inst, sym_order=torch.ones(1, 2, dtype=torch.long), n_bins=m)
    assert float(L2.total) == pytest.approx(float(L.total.detach()), abs=1e-7)


def test_loss_no_annotated_pixels_is_zero_with_graph():
    m = 4
    logits = torch.randn(1, 12, 2, 2, requires_grad=True)
    L = noc_loss(logits, torch.full((1, 3, 2, 2), float("nan")), torch.zeros(1, 2, 2, dtype=torch.long),
                 sym_order=torch.ones(1, 1, dtype=torch.long), n_bins=m)
    assert L.n_pixels == 0 and float(L.total.detach()) == 0
    L.total.backward()  # still differentiable (DDP needs every parameter in the graph)


def test_symmetric_loss_rotated_target():
    """A prediction equal to the target rotated 90 deg about up: 0 loss with ROTATE_UP_4, > 0 with NONE."""
    m = 8
    _bins, target, inst = _problem(m, seed=3)
    rotated = rotate_noc_about_up(target.permute(0, 2, 3, 1), 4)[1].permute(0, 3, 1, 2)  # (1,3,H,W)
    rot_bins = (rotated * m).floor().long().clamp(0, m - 1)
    logits = _peaked_logits(rot_bins, m)
    sym4 = torch.tensor([[4]])
    none = torch.tensor([[1]])
    assert float(noc_loss(logits, target, inst, sym_order=sym4, n_bins=m).total) < 1e-5
    assert float(noc_loss(logits, target, inst, sym_order=none, n_bins=m).total) > 1.0
    # INF symmetry (36 steps) contains the 90 deg rotation too
    assert float(noc_loss(logits, target, inst, sym_order=torch.tensor([[INF_SYMMETRY_STEPS]]), n_bins=m).total) < 1e-5


def test_symmetric_minimum_is_per_instance():
    """Two instances, one predicted rotated by 90 deg, one by 180 deg: ROTATE_UP_2 only helps the second."""
    m = 8
    _bins, target, _ = _problem(m, H=4, W=4, seed=5)
    inst = torch.zeros(1, 4, 4, dtype=torch.long)
    inst[0, 2:] = 1
    t = target.permute(0, 2, 3, 1)
    pred = t.clone()
    pred[0, :2] = rotate_noc_about_up(t[0, :2], 4)[1]
    pred[0, 2:] = rotate_noc_about_up(t[0, 2:], 4)[2]
    logits = _peaked_logits((pred.permute(0, 3, 1, 2) * m).floor().long().clamp(0, m - 1), m)
    both4 = noc_loss(logits, target, inst, sym_order=torch.tensor([[4, 4]]), n_bins=m)
    first1_second2 = noc_loss(logits, target, inst, sym_order=torch.tensor([[1, 2]]), n_bins=m)
    first4_second1 = noc_loss(logits, target, inst, sym_order=torch.tensor([[4, 1]]), n_bins=m)
    assert float(both4.total) < 1e-5
    assert float(first1_second2.total) > 1.0  # the first instance is not forgiven
    assert float(first4_second1.total) > 1.0  # the second instance is not forgiven
    # only the first instance's pixels contribute in first1_second2
    lg_fixed = noc_loss(logits, target, inst, sym_order=torch.tensor([[4, 2]]), n_bins=m)
    assert float(lg_fixed.total) < 1e-5


def test_loss_shape_errors():
    with pytest.raises(InputError, match="target"):
        noc_loss(torch.zeros(1, 12, 2, 2), torch.zeros(1, 3, 3, 3), torch.zeros(1, 2, 2, dtype=torch.long),
                 sym_order=torch.ones(1, 1, dtype=torch.long), n_bins=4)
    with pytest.raises(InputError, match="instance"):
        noc_loss(torch.zeros(1, 12, 2, 2), torch.zeros(1, 3, 2, 2), torch.full((1, 2, 2), 3, dtype=torch.long),
                 sym_order=torch.ones(1, 1, dtype=torch.long), n_bins=4)


def test_symmetric_noc_error():
    t = torch.tensor([[1.0, 0.5, 0.5], [0.5, 0.5, 1.0]])
    p = rotate_noc_about_up(t, 2)[1]  # 180 deg
    assert float(symmetric_noc_error(p, t, 2).max()) < 1e-6
    e1 = symmetric_noc_error(p, t, 1)
    torch.testing.assert_close(e1, torch.tensor([1.0, 1.0]))
    assert math.isclose(float(symmetric_noc_error(t + 0.1, t, 1)[0]), math.sqrt(0.03), rel_tol=1e-5)
