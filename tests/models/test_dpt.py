import pytest
import torch

from sufleca.errors import InputError
from sufleca.models.dpt import DPTHead, ResidualUnit


def test_cnn_taps():
    head = DPTHead((8, 16, 24, 32), dim=12, hidden=16)
    taps = [torch.randn(2, c, 32 // 2**i, 40 // 2**i) for i, c in enumerate((8, 16, 24, 32))]
    out = head(taps)
    assert out["descriptors"].shape == (2, 12, 32, 40) and out["descriptors"].dtype == torch.float32
    torch.testing.assert_close(out["descriptors"].norm(dim=1), torch.ones(2, 32, 40))
    torch.testing.assert_close(torch.nn.functional.normalize(out["features"], dim=1), out["descriptors"])


def test_vit_taps_resampled_x4_x2_x1_x05():
    head = DPTHead((32, 32, 32, 32), dim=10, hidden=16, resample=(4, 2, 1, 0.5))
    taps = [torch.randn(1, 32, 8, 8) for _ in range(4)]
    out = head(taps)
    assert out["descriptors"].shape == (1, 10, 32, 32)  # 4x the patch grid
    assert [tuple(rs(pj(t)).shape[-2:]) for t, pj, rs in zip(taps, head.proj, head.resample)] == \
        [(32, 32), (16, 16), (8, 8), (4, 4)]


def test_every_tap_contributes():
    torch.manual_seed(0)
    head = DPTHead((4, 4, 4, 4), dim=6, hidden=8)
    taps = [torch.randn(1, 4, 16 // 2**i, 16 // 2**i, requires_grad=True) for i in range(4)]
    head(taps)["features"].sum().backward()
    assert all(t.grad is not None and float(t.grad.abs().sum()) > 0 for t in taps)


def test_residual_unit_identity_at_zero_weights():
    ru = ResidualUnit(8)
    for p in ru.conv2.parameters():
        torch.nn.init.zeros_(p)
    x = torch.randn(1, 8, 5, 5)
    torch.testing.assert_close(ru(x), x)


def test_bad_arguments():
    with pytest.raises(InputError, match="4 taps"):
        DPTHead((8, 8, 8), dim=4)
    with pytest.raises(InputError, match="resample factor"):
        DPTHead((8, 8, 8, 8), dim=4, resample=(3, 2, 1, 0.5))
    with pytest.raises(InputError, match="expected 4 taps"):
        DPTHead((8, 8, 8, 8), dim=4)([torch.zeros(1, 8, 4, 4)])
