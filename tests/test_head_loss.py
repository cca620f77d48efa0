"""disparity_loss on a hand-computed case, its mask, its errors and the no-valid-pixel batch."""

from __future__ import annotations

import pytest
import torch

from stereomamba.models.loss import disparity_loss


def test_loss_hand_computed() -> None:
    gt = torch.tensor([[[1.0, 2.0, 0.0, 200.0]]])  # the last two pixels are invalid (0, >= max_disp)
    p0 = torch.tensor([[[1.5, 4.0, 9.0, 9.0]]])  # errors 0.5 (quadratic: 0.125), 2 (linear: 1.5)
    p1 = torch.tensor([[[1.0, 2.0, 7.0, 7.0]]])  # exact: 0
    # smooth-L1 (beta 1): 0.5 e^2 for |e| < 1, |e| - 0.5 otherwise; mean over the 2 valid pixels
    expected = 0.7 * (0.125 + 1.5) / 2 + 1.0 * 0.0
    got = disparity_loss([p0, p1], gt, 192, weights=(0.7, 1.0))
    assert got.item() == pytest.approx(expected, abs=1e-7)


def test_default_weights_take_four_maps() -> None:
    gt = torch.full((1, 2, 2), 3.0)
    preds = [torch.full((1, 2, 2), 3.0 + k) for k in range(4)]  # errors 0, 1, 2, 3
    expected = 0.5 * 0 + 0.5 * 0.5 + 0.7 * 1.5 + 1.0 * 2.5
    assert disparity_loss(preds, gt, 192).item() == pytest.approx(expected)


def test_loss_gradient_only_from_valid_pixels() -> None:
    pred = torch.tensor([[[5.0, 5.0]]], requires_grad=True)
    gt = torch.tensor([[[1.0, 0.0]]])
    disparity_loss([pred], gt, 192, weights=(1.0,)).backward()
    assert pred.grad is not None
    assert pred.grad.tolist() == [[[1.0, 0.0]]]


def test_no_valid_pixel_gives_zero_with_graph() -> None:
    pred = torch.rand(1, 3, 3, requires_grad=True)
    loss = disparity_loss([pred, pred * 2], torch.zeros(1, 3, 3), 192, weights=(0.5, 1.0))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.equal(pred.grad, torch.zeros_like(pred))


def test_loss_errors() -> None:
    gt = torch.ones(1, 2, 2)
    with pytest.raises(ValueError, match="2 prediction\\(s\\) but 4 weight\\(s\\)"):
        disparity_loss([gt, gt], gt, 192)
    with pytest.raises(ValueError, match="prediction 0 has shape"):
        disparity_loss([torch.ones(1, 2, 3)], gt, 192, weights=(1.0,))
    with pytest.raises(ValueError, match="B x H x W"):
        disparity_loss([gt[0]], gt[0], 192, weights=(1.0,))
