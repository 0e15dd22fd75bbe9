"""CenterNet detection heads and the identity-embedding head, one set per GNN layer."""

from __future__ import annotations

from torch import Tensor, nn

HEAD_NAMES = ("hm", "wh", "id", "reg")
HEATMAP_BIAS = -2.19  # sigmoid(-2.19) ~ 0.1: the focal-loss prior of CenterNet


def _head(in_channels: int, hidden: int, out_channels: int, bias_fill: float | None,
          kernel: int = 3) -> nn.Sequential:
    """k x k conv -> ReLU -> 1x1 conv; index names 0 and 2 match the released checkpoints."""
    head = nn.Sequential(
        nn.Conv2d(in_channels, hidden, kernel, padding=kernel // 2, bias=True),
        nn.ReLU(inplace=True),
        nn.Conv2d(hidden, out_channels, 1, bias=True),
    )
    for m in head.modules():
        if isinstance(m, nn.Conv2d) and m.bias is not None:
            nn.init.zeros_(m.bias)
    if bias_fill is not None:
        nn.init.constant_(conv_bias(head[2]), bias_fill)
    return head


def conv_bias(conv: nn.Module) -> Tensor:
    """The bias of one of the heads' convolutions (indices 0 and 2 of a head; all are built with a bias)."""
    if not isinstance(conv, nn.Conv2d) or conv.bias is None:
        raise TypeError(f"expected a head's Conv2d with a bias, got {type(conv).__name__}")
    return conv.bias


class HeadSet(nn.Module):
    """The four heads on one feature map ``[N, C, h, w]``.

    Outputs (all at stride 4):
        hm: ``[N, 1, h, w]`` centre heatmap logits (sigmoid gives the score).
        wh: ``[N, 2, h, w]`` box width and height in feature-map pixels.
        reg: ``[N, 2, h, w]`` sub-pixel centre offset.
        id: ``[N, D, h, w]`` identity embedding (not normalised).
    """

    def __init__(self, in_channels: int, hidden: int, emb_dim: int, kernel: int = 3) -> None:
        super().__init__()
        self.hm = _head(in_channels, hidden, 1, HEATMAP_BIAS, kernel)
        self.wh = _head(in_channels, hidden, 2, None, kernel)
        self.id = _head(in_channels, hidden, emb_dim, None, kernel)
        self.reg = _head(in_channels, hidden, 2, None, kernel)

    def forward(self, feat: Tensor) -> dict[str, Tensor]:
        return {name: getattr(self, name)(feat) for name in HEAD_NAMES}
