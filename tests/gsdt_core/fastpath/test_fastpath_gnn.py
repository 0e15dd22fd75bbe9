"""CollapsedGNN (gsdt_core.fastpath.gnn) gives the layer-by-layer last map, and the heads reading it factored
(``AffineMap``) give the dense map's detections."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest
import torch

from gsdt_core.config import light_config
from gsdt_core.fastpath import AffineMap, CollapsedGNN, build_inference_net, detect, layer_features
from gsdt_core.fastpath import gnn as fastpath_gnn
from gsdt_core.models.factory import build_model
from gsdt_core.models.gsdt import TrackletBatch
from gsdt_core.pipeline import Engine, StreamOptions
from gsdt_core.precision import resolve_precision

SAMPLE = Path(__file__).resolve().parents[3] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("aggr", ["add", "mean"])
def test_collapsed_gnn_gives_the_layer_by_layer_last_map(residual: bool, aggr: str) -> None:
    """CollapsedGNN: pixels outside every window through the composed affine map, the windows' subgraph layer by
    layer -- the same last-layer map as GSDT's full graph, with tracklets in two images, one at a border."""
    cfg = light_config().replace(input_width=160, input_height=128, num_gnn_layers=3, gnn_residual=residual,
                                 gnn_aggr=aggr, name="t-light")
    torch.manual_seed(1)
    model = build_model(cfg).eval()
    net = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    assert isinstance(net, CollapsedGNN)
    features = torch.randn(2, model.channels, 32, 40).contiguous(memory_format=torch.channels_last)
    boxes = torch.tensor([[30.0, 20.0, 60.0, 90.0], [0.0, 0.0, 12.0, 30.0], [100.0, 60.0, 150.0, 128.0]])
    tracklets = TrackletBatch(torch.randn(3, model.channels), boxes, torch.tensor([0, 0, 1]))
    with torch.inference_mode():
        for tr in (tracklets, None):
            ref = model.layer_maps(features, tr, [3])[3]
            got = net.layer_maps(features, tr, [3])[3]
            torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
        # an intermediate layer asked for: the layer-by-layer path, the same maps
        both = net.layer_maps(features, tracklets, [1, 3])
        torch.testing.assert_close(both[1], model.layer_maps(features, tracklets, [1])[1], atol=1e-4, rtol=1e-4)


def test_heads_on_the_factored_map_give_the_dense_maps_detections() -> None:
    """The bundled model on a real frame, tracked for a few frames so that the graph has tracklets: the heatmap
    head folded into the GNN's product (``detect_affine``) gives the detections of the dense last map, at
    window pixels and elsewhere; with k x k heads (k = 3) it falls back to the dense map."""
    fp32 = Engine.load(precision="fp32")
    net = fp32.network()
    assert isinstance(net, CollapsedGNN) and net.config.head_kernel == 1
    frames = [cv2.imread(str(p)) for p in sorted((SAMPLE / "img1").glob("*.jpg"))[:6]]
    state = fp32.new_stream(StreamOptions(fps=25, input_size=(768, 576)))
    for image in frames[:5]:
        fp32.step(state, image)
    assert len(state.node_ids) >= 3
    batch, boxes_lb = fp32._letterbox_batch([frames[5]])
    tracklets = fp32._tracklets([state], boxes_lb)
    last = net.num_layers
    with torch.inference_mode():
        features = net.backbone(batch)
        factored = layer_features(net, features, tracklets, [last])[last]
        assert isinstance(factored, AffineMap) and factored.window.numel() > 500
        dense = net.layer_maps(features, tracklets, [last])[last]
        torch.testing.assert_close(factored.dense(), dense, atol=1e-4, rtol=1e-4)
        got = detect(net.heads[last], factored, 64, net.config.down_ratio)
        ref = detect(net.heads[last], dense, 64, net.config.down_ratio)
    torch.testing.assert_close(got.scores, ref.scores, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(got.boxes, ref.boxes, atol=1e-2, rtol=1e-4)
    torch.testing.assert_close(got.embeddings, ref.embeddings, atol=1e-4, rtol=1e-4)
    # the peaks read rows both inside the tracklets' windows and outside them
    centres = (ref.boxes[0, :, :2] + ref.boxes[0, :, 2:]) / (2 * net.config.down_ratio)  # [K, 2] x, y cells
    cells = centres[:, 1].floor().long() * dense.shape[-1] + centres[:, 0].floor().long()
    inside = torch.isin(cells, factored.window)
    assert bool(inside.any()) and bool((~inside).any())

    cfg = light_config().replace(input_width=160, input_height=128, num_gnn_layers=3, head_kernel=3, name="t-light")
    torch.manual_seed(2)
    model = build_model(cfg).eval()
    net3 = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    features3 = torch.randn(1, model.channels, 32, 40).contiguous(memory_format=torch.channels_last)
    tr = TrackletBatch(torch.randn(1, model.channels), torch.tensor([[30.0, 20.0, 60.0, 90.0]]), torch.tensor([0]))
    with torch.inference_mode():
        a = detect(net3.heads[3], layer_features(net3, features3, tr, [3])[3], 20, cfg.down_ratio)
        b = detect(net3.heads[3], net3.layer_maps(features3, tr, [3])[3], 20, cfg.down_ratio)
    torch.testing.assert_close(a.scores, b.scores)
    torch.testing.assert_close(a.boxes, b.boxes)


@pytest.mark.parametrize("dense_entries", [0, 2**30], ids=["csr", "dense"])
@pytest.mark.parametrize("aggr", ["add", "mean"])
def test_collapsed_gnn_in_a_crowd_of_overlapping_windows(aggr: str, dense_entries: int,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """60 tracklets over a 32 x 40 map, most windows overlapping many others (a pixel in up to dozens of them)
    and some partly outside: the subgraph's products, CSR or dense, give GSDT's full-graph last map."""
    monkeypatch.setattr(fastpath_gnn, "DENSE_WINDOW_ENTRIES", dense_entries)
    cfg = light_config().replace(input_width=160, input_height=128, num_gnn_layers=3, gnn_aggr=aggr, name="t-light")
    torch.manual_seed(3)
    model = build_model(cfg).eval()
    net = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    assert isinstance(net, CollapsedGNN)
    features = torch.randn(1, model.channels, 32, 40).contiguous(memory_format=torch.channels_last)
    centres = torch.rand(60, 2) * torch.tensor([190.0, 150.0]) - 15.0  # some beyond the borders
    boxes = torch.cat([centres - 8.0, centres + 8.0], dim=1)
    tracklets = TrackletBatch(torch.randn(60, model.channels), boxes, torch.zeros(60, dtype=torch.long))
    with torch.inference_mode():
        ref = model.layer_maps(features, tracklets, [3])[3]
        got = net.layer_maps(features, tracklets, [3])[3]
    torch.testing.assert_close(got, ref, atol=2e-4, rtol=2e-4)
