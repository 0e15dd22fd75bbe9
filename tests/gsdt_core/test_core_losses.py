import math

import torch

from gsdt_core.losses import GSDTLoss, focal_loss, masked_l1


def test_focal_loss_matches_hand_computation() -> None:
    # 1x1x1x3 map: one positive (target 1, p = 0.8), one near-centre negative (target 0.5, p = 0.3),
    # one background (target 0, p = 0.1). alpha 2, beta 4.
    p = torch.tensor([0.8, 0.3, 0.1])
    logits = torch.log(p / (1 - p)).view(1, 1, 1, 3)
    target = torch.tensor([1.0, 0.5, 0.0]).view(1, 1, 1, 3)
    pos = math.log(0.8) * 0.2 ** 2
    neg = math.log(0.7) * 0.3 ** 2 * 0.5 ** 4 + math.log(0.9) * 0.1 ** 2 * 1.0
    expected = -(pos + neg) / 1
    assert abs(float(focal_loss(logits, target)) - expected) < 1e-6
    # An ignore region removes the background pixel's negative term.
    ignore = torch.tensor([False, False, True]).view(1, 1, 1, 3)
    expected_ign = -(pos + math.log(0.7) * 0.3 ** 2 * 0.5 ** 4)
    assert abs(float(focal_loss(logits, target, ignore)) - expected_ign) < 1e-6


def test_masked_l1_only_at_object_centres() -> None:
    pred = torch.zeros(1, 2, 2, 2)
    pred[0, :, 1, 0] = torch.tensor([3.0, 4.0])  # flat index 2
    ind = torch.tensor([[2, 0]])
    mask = torch.tensor([[True, False]])
    target = torch.tensor([[[1.0, 1.0], [100.0, 100.0]]])
    got = float(masked_l1(pred, ind, mask, target))
    assert abs(got - (2.0 + 3.0) / 2) < 1e-3


def test_total_loss_weights_and_uncertainty() -> None:
    loss = GSDTLoss(num_identities=10, emb_dim=4)
    b, h, w = 1, 4, 4
    out = {"hm": torch.zeros(b, 1, h, w), "wh": torch.zeros(b, 2, h, w), "reg": torch.zeros(b, 2, h, w),
           "id": torch.randn(b, 4, h, w)}
    hm = torch.zeros(b, 1, h, w)
    hm[0, 0, 1, 1] = 1.0
    targets = {"hm": hm, "ind": torch.tensor([[5]]), "mask": torch.tensor([[True]]),
               "wh": torch.tensor([[[2.0, 4.0]]]), "reg": torch.tensor([[[0.5, 0.5]]]), "ids": torch.tensor([[3]])}
    total, stats = loss({0: out, 1: out}, targets)
    terms = loss.layer_losses(out, targets)
    det = float(terms["hm"]) + 0.1 * float(terms["wh"]) + float(terms["reg"])
    assert abs(stats["l0/det"] - det) < 1e-5 and abs(stats["det"] - 2 * det) < 1e-4
    expected = 0.5 * (math.exp(1.85) * 2 * det + math.exp(1.05) * 2 * float(terms["id"].detach()) - 1.85 - 1.05)
    assert abs(float(total.detach()) - expected) < 1e-3
