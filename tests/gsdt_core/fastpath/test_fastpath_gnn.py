"""CollapsedGNN (gsdt_core.fastpath.gnn) gives the layer-by-layer last map."""

from __future__ import annotations

import pytest
import torch

from gsdt_core.config import light_config
from gsdt_core.fastpath import CollapsedGNN, build_inference_net
from gsdt_core.models.factory import build_model
from gsdt_core.models.gsdt import TrackletBatch
from gsdt_core.precision import resolve_precision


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
