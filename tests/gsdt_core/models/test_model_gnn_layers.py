import pytest
import torch

from gsdt_core.config import GNNType
from gsdt_core.models.gnn_layers import AGNNConv, GraphConv, build_gnn_layer
from gsdt_core.models.graph import build_graph


def _graph(c: int = 8):
    # 1 image 6x7, two tracklets with 3x3 windows (one clipped at the border).
    g = build_graph(torch.tensor([[3, 2], [0, 5]]), torch.tensor([0, 0]), batch=1, height=6, width=7, window=3)
    x = torch.randn(g.num_nodes, c)
    return g, x


@pytest.mark.parametrize("kind", list(GNNType))
def test_layer_changes_exactly_the_joined_pixels(kind: GNNType) -> None:
    g, x = _graph()
    layer = build_gnn_layer(kind, 8, gat_heads=2).eval()
    src, dst = g.directed_edges()
    with torch.no_grad():
        with_edges = layer(x, src, dst)
        without = layer(x, src[:0], dst[:0])  # same nodes, no edges: every node's own term only
    joined = torch.zeros(g.num_nodes, dtype=torch.bool)
    joined[g.pixel] = True
    joined[g.num_pixels:] = True  # tracklet nodes receive messages too
    changed = ~torch.isclose(with_edges, without, atol=1e-6).all(dim=1)
    assert torch.equal(changed, joined)
    assert with_edges.shape == x.shape


def test_graphconv_is_eq7_root_term_plus_sum_of_neighbours() -> None:
    g, x = _graph()
    layer = GraphConv(8)
    src, dst = g.directed_edges()
    with torch.no_grad():
        out = layer(x, src, dst)
        rho1 = lambda h: h @ layer.lin_root.weight.T + layer.lin_rel.bias  # noqa: E731
        rho2 = lambda h: h @ layer.lin_rel.weight.T  # noqa: E731
        # A pixel outside both windows keeps only rho1.
        outside = 6 * 7 - 1  # pixel (5, 6)
        assert outside not in g.pixel.tolist()
        torch.testing.assert_close(out[outside], rho1(x[outside]))
        # Tracklet 0 (node 42) sums rho2 over its 9 window pixels.
        t0 = g.num_pixels
        nb = g.pixel[g.tracklet == 0]
        assert nb.numel() == 9
        torch.testing.assert_close(out[t0], rho1(x[t0]) + rho2(x[nb]).sum(0), atol=1e-5, rtol=1e-5)
        # Pixel (2, 3), the centre of tracklet 0's window, gets exactly that tracklet's message.
        p = 2 * 7 + 3
        torch.testing.assert_close(out[p], rho1(x[p]) + rho2(x[t0]), atol=1e-5, rtol=1e-5)


def test_agnnconv_leaves_unjoined_nodes_unchanged_and_mixes_joined_ones() -> None:
    g, x = _graph()
    layer = AGNNConv(8)
    src, dst = g.directed_edges()
    with torch.no_grad():
        out = layer(x, src, dst)
    torch.testing.assert_close(out[6 * 7 - 1], x[6 * 7 - 1])
    # Centre pixel of tracklet 0: softmax over {itself, tracklet 0} of beta * cosine.
    p, t = 2 * 7 + 3, g.num_pixels
    xn = torch.nn.functional.normalize(x, dim=1)
    logits = torch.stack([xn[p] @ xn[p], xn[p] @ xn[t]])
    w = torch.softmax(logits, 0)
    torch.testing.assert_close(out[p], w[0] * x[p] + w[1] * x[t], atol=1e-5, rtol=1e-5)


def test_graphconv_mean_divides_by_the_number_of_neighbours() -> None:
    g, x = _graph()
    add, mean = GraphConv(8), GraphConv(8, aggr="mean")
    mean.load_state_dict(add.state_dict())  # same parameters, same names: checkpoints carry over
    src, dst = g.directed_edges()
    with torch.no_grad():
        rho1 = lambda h: h @ add.lin_root.weight.T + add.lin_rel.bias  # noqa: E731
        rho2 = lambda h: h @ add.lin_rel.weight.T  # noqa: E731
        out = mean(x, src, dst)
        t0 = g.num_pixels
        nb = g.pixel[g.tracklet == 0]
        torch.testing.assert_close(out[t0], rho1(x[t0]) + rho2(x[nb]).mean(0), atol=1e-5, rtol=1e-5)
        outside = 6 * 7 - 1  # no neighbours: the root term alone, as with add
        torch.testing.assert_close(out[outside], rho1(x[outside]))
    with pytest.raises(ValueError, match="'add' or 'mean'"):
        GraphConv(8, aggr="max")


@pytest.mark.parametrize("aggr", ["add", "mean"])
def test_graphconv_dense_neighbour_sum_equals_the_sparse_one(aggr: str) -> None:
    # The GPU path sums over every node (no torch.unique, whose data-dependent size would sync the device);
    # the CPU path over the nodes with edges only. Both on the CPU here: the same values.
    g, x = _graph()
    layer = GraphConv(8, aggr=aggr)
    src, dst = g.directed_edges()
    with torch.no_grad():
        root = torch.nn.functional.linear(x, layer.lin_root.weight, layer.lin_rel.bias)
        sparse = layer.add_neighbours(root.clone(), x, src, dst, sparse=True)
        dense = layer.add_neighbours(root.clone(), x, src, dst, sparse=False)
    torch.testing.assert_close(dense, sparse, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(dense, root)  # the neighbour term is there
