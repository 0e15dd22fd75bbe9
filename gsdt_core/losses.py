"""Training losses, apart from the model (paper Section III-A/B/D).

Per layer l: ``L_det = 1 * focal(hm) + 0.1 * L1(wh) + 1 * L1(reg)`` and the identity cross-entropy ``L_emb``
through one linear classifier over the dataset's identities, on embeddings L2-normalised and scaled by
``sqrt(2) * log(M - 1)`` (M identities). Summed over all layers and balanced by learned uncertainty weights
(Kendall et al.): ``0.5 * (exp(-s_det) L_det + exp(-s_id) L_emb + s_det + s_id)``, with s_det = -1.85 and
s_id = -1.05 at the start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def focal_loss(logits: Tensor, target: Tensor, ignore: Tensor | None = None,
               alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss.

    Args:
        logits: ``[B, 1, h, w]`` heatmap logits.
        target: ``[B, 1, h, w]`` Gaussian target; exactly 1 at object centres.
        ignore: ``[B, 1, h, w]`` bool, True where no negative loss applies (ignore regions).
    Returns:
        ``-(sum_pos (1-p)^a log p + sum_neg (1-y)^b p^a log(1-p)) / num_pos`` (or the negative sum when no positive).
    """
    pred = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    target = target.float()
    pos = target.eq(1).float()
    neg = target.lt(1).float()
    if ignore is not None:
        neg = neg * (~ignore).float()
    pos_loss = (torch.log(pred) * (1 - pred).pow(alpha) * pos).sum()
    neg_loss = (torch.log(1 - pred) * pred.pow(alpha) * (1 - target).pow(beta) * neg).sum()
    num_pos = pos.sum()
    if num_pos == 0:
        return -neg_loss
    return -(pos_loss + neg_loss) / num_pos


def gather_at(feat: Tensor, ind: Tensor) -> Tensor:
    """Values of ``feat [B, C, h, w]`` at flat indices ``ind [B, K]`` -> ``[B, K, C]``."""
    b, c = feat.shape[:2]
    flat = feat.reshape(b, c, -1)
    idx = ind.unsqueeze(1).expand(b, c, ind.shape[1])
    return flat.gather(2, idx).permute(0, 2, 1)


def masked_l1(pred: Tensor, ind: Tensor, mask: Tensor, target: Tensor) -> Tensor:
    """L1 between ``pred [B, C, h, w]`` gathered at ``ind [B, K]`` and ``target [B, K, C]`` where ``mask [B, K]``."""
    got = gather_at(pred, ind).float()
    m = mask.unsqueeze(-1).float().expand_as(got)
    return F.l1_loss(got * m, target.float() * m, reduction="sum") / (m.sum() + 1e-4)


@dataclass(frozen=True)
class LossWeights:
    heatmap: float = 1.0
    size: float = 0.1
    offset: float = 1.0


class GSDTLoss(nn.Module):
    """Total loss over every layer's heads; holds the identity classifier and the uncertainty weights.

    Args:
        num_identities: M, identities in the training data (the classifier's classes).
        emb_dim: D of the identity head.
    """

    def __init__(self, num_identities: int, emb_dim: int, weights: LossWeights = LossWeights(),
                 s_det: float = -1.85, s_id: float = -1.05) -> None:
        super().__init__()
        if num_identities < 2:
            raise ValueError(f"need at least 2 identities for the identity loss, got {num_identities}")
        self.weights = weights
        self.classifier = nn.Linear(emb_dim, num_identities)
        self.emb_scale = math.sqrt(2) * math.log(num_identities - 1) if num_identities > 2 else 1.0
        self.s_det = nn.Parameter(torch.tensor([s_det]))
        self.s_id = nn.Parameter(torch.tensor([s_id]))

    def layer_losses(self, out: dict[str, Tensor], targets: dict[str, Tensor]) -> dict[str, Tensor]:
        """Loss terms of one layer's heads against the batch targets (see ``training.targets``)."""
        ind, mask = targets["ind"], targets["mask"]
        hm = focal_loss(out["hm"], targets["hm"], targets.get("hm_ignore"))
        wh = masked_l1(out["wh"], ind, mask, targets["wh"])
        reg = masked_l1(out["reg"], ind, mask, targets["reg"])
        det = self.weights.heatmap * hm + self.weights.size * wh + self.weights.offset * reg
        ids = targets["ids"]
        keep = mask & (ids >= 0)
        if keep.any():
            emb = gather_at(out["id"], ind)[keep].float()  # [P, D]
            emb = self.emb_scale * F.normalize(emb, dim=1)
            ident = F.cross_entropy(self.classifier(emb), ids[keep])
        else:
            ident = det.new_zeros(())
        return {"hm": hm, "wh": wh, "reg": reg, "det": det, "id": ident}

    def forward(self, layers: dict[int, dict[str, Tensor]],
                targets: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """``(total, stats)``: stats hold every term per layer (``l{l}/hm`` ...) and the uncertainty weights."""
        det_sum = None
        id_sum = None
        stats: dict[str, float] = {}
        for layer, out in sorted(layers.items()):
            terms = self.layer_losses(out, targets)
            for k, v in terms.items():
                stats[f"l{layer}/{k}"] = float(v.detach())
            det_sum = terms["det"] if det_sum is None else det_sum + terms["det"]
            id_sum = terms["id"] if id_sum is None else id_sum + terms["id"]
        if det_sum is None or id_sum is None:
            raise ValueError("no layer outputs to compute a loss on")
        total = 0.5 * (torch.exp(-self.s_det) * det_sum + torch.exp(-self.s_id) * id_sum
                       + self.s_det + self.s_id)
        total = total.squeeze()
        stats.update({"det": float(det_sum.detach()), "id": float(id_sum.detach()),
                      "s_det": float(self.s_det.detach()), "s_id": float(self.s_id.detach()),
                      "total": float(total.detach())})
        return total, stats
