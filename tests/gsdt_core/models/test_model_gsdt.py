import pytest
import torch
from torch import nn

from gsdt_core.config import GNNType, ModelConfig, paper_config
from gsdt_core.losses import GSDTLoss
from gsdt_core.models.factory import build_model
from gsdt_core.models.gnn_layers import build_gnn_layer
from gsdt_core.models.gsdt import GSDT, TrackletBatch
from gsdt_core.models.heads import HeadSet

from model_helpers import TinyBackbone


def tiny_gsdt(kind: GNNType, layers: int, c: int = 16, emb: int = 8) -> GSDT:
    cfg = ModelConfig(feat_channels=c, gnn_type=kind, num_gnn_layers=layers, emb_dim=emb, head_conv=8,
                      input_width=64, input_height=32, window=3)
    gnn = nn.ModuleList(build_gnn_layer(kind, c, 2) for _ in range(layers))
    heads = nn.ModuleList(HeadSet(c, 8, emb) for _ in range(layers + 1))
    return GSDT(TinyBackbone(c), gnn, heads, cfg)


def _tracklets(c: int) -> TrackletBatch:
    boxes = torch.tensor([[4.0, 4.0, 20.0, 28.0], [30.0, 2.0, 50.0, 30.0], [0.0, 0.0, 8.0, 8.0]])
    return TrackletBatch(torch.randn(3, c), boxes, torch.tensor([0, 1, 1]))


@pytest.mark.parametrize("kind", list(GNNType))
@pytest.mark.parametrize("layers", [0, 1, 2, 3])
def test_output_shapes_for_every_gnn_and_depth(kind: GNNType, layers: int) -> None:
    model = tiny_gsdt(kind, layers).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 32, 64), _tracklets(16))
    assert sorted(out.layers) == list(range(layers + 1))
    for heads in out.layers.values():
        assert heads["hm"].shape == (2, 1, 8, 16) and heads["wh"].shape == (2, 2, 8, 16)
        assert heads["reg"].shape == (2, 2, 8, 16) and heads["id"].shape == (2, 8, 8, 16)
    assert out.features.shape == (2, 16, 8, 16)
    # The heatmap prior: bias -2.19 on every layer's heatmap head.
    for hs in model.heads:
        assert torch.allclose(hs.hm[2].bias, torch.tensor([-2.19]))


def test_gnn_output_depends_on_tracklets_only_inside_their_windows() -> None:
    model = tiny_gsdt(GNNType.GRAPH_CONV, 1).eval()
    x = torch.rand(1, 3, 32, 64)
    tb = TrackletBatch(torch.randn(1, 16), torch.tensor([[20.0, 8.0, 28.0, 24.0]]), torch.tensor([0]))
    with torch.no_grad():
        a = model(x, tb).layers[1]["hm"]
        b = model(x, None).layers[1]["hm"]
    diff = (a - b).abs()[0, 0] > 1e-6
    ys, xs = torch.nonzero(diff, as_tuple=True)
    # Centre cell (6, 4), window 3 -> cells x 5..7, y 3..5, widened by one cell by the heads' 3x3 conv.
    assert diff.any() and int(xs.min()) >= 4 and int(xs.max()) <= 8 and int(ys.min()) >= 2 and int(ys.max()) <= 6


def test_gradients_reach_the_backbone_from_every_layer_loss() -> None:
    model = tiny_gsdt(GNNType.GRAPH_CONV, 3).train()
    loss_fn = GSDTLoss(num_identities=5, emb_dim=8)
    prev, cur = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    out = model.forward_train(prev, cur,
                              [torch.tensor([[4.0, 4.0, 20.0, 28.0]]), torch.tensor([[30.0, 2.0, 50.0, 30.0]])])
    hm = torch.zeros(2, 1, 8, 16)
    hm[0, 0, 4, 3] = 1.0
    hm[1, 0, 4, 10] = 1.0
    targets = {"hm": hm, "ind": torch.tensor([[4 * 16 + 3], [4 * 16 + 10]]), "mask": torch.tensor([[True], [True]]),
               "wh": torch.tensor([[[4.0, 6.0]], [[5.0, 7.0]]]), "reg": torch.zeros(2, 1, 2),
               "ids": torch.tensor([[1], [3]])}
    first_conv = model.backbone.net[0].weight
    for layer in range(4):
        model.zero_grad()
        total, _ = loss_fn({layer: out.layers[layer]}, targets)
        total.backward(retain_graph=True)
        assert first_conv.grad is not None and float(first_conv.grad.abs().sum()) > 0, layer
        assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for p in model.heads[(layer + 1) % 4].parameters())


def test_paper_configuration_builds_dla34_dcn_with_three_graphconv_layers() -> None:
    cfg = paper_config().replace(input_width=128, input_height=64)
    model = build_model(cfg).eval()
    assert len(model.gnn) == 3 and all(type(g).__name__ == "GraphConv" for g in model.gnn)
    with torch.no_grad():
        x = torch.rand(1, 3, 64, 128)
        tracklets = TrackletBatch(torch.randn(1, 64), torch.tensor([[40.0, 10.0, 60.0, 60.0]]), torch.tensor([0]))
        out = model(x, tracklets, head_layers=[3])
    assert list(out.layers) == [3] and out.layers[3]["id"].shape == (1, 512, 16, 32)
    assert out.features.shape == (1, 64, 16, 32)
