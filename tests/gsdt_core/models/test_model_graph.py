import torch

from gsdt_core.models.graph import build_graph, tracklet_centres


def test_window_edges_count_and_positions_inside_the_map() -> None:
    # One tracklet well inside a 20x30 map: a full 5x5 window, edges to exactly those pixels.
    g = build_graph(torch.tensor([[10, 8]]), torch.tensor([0]), batch=1, height=20, width=30, window=5)
    assert g.num_pairs == 25
    ys, xs = g.pixel // 30, g.pixel % 30
    assert set(zip(ys.tolist(), xs.tolist(), strict=True)) == {(y, x) for y in range(6, 11) for x in range(8, 13)}
    assert g.num_nodes == 20 * 30 + 1


def test_window_is_clipped_at_borders_without_wrap_around() -> None:
    # Corner tracklet at (0, 0) with s = 15: only the 8x8 quadrant inside the map, nothing from the far side.
    g = build_graph(torch.tensor([[0, 0]]), torch.tensor([0]), batch=1, height=20, width=30, window=15)
    assert g.num_pairs == 8 * 8
    ys, xs = g.pixel // 30, g.pixel % 30
    assert int(xs.max()) == 7 and int(ys.max()) == 7 and int(xs.min()) == 0 and int(ys.min()) == 0
    # Right edge: x in 25..29 only, no wrap to x = 0..2 of the next row.
    g = build_graph(torch.tensor([[29, 10]]), torch.tensor([0]), batch=1, height=20, width=30, window=7)
    xs = g.pixel % 30
    assert g.num_pairs == 4 * 7 and int(xs.min()) == 26
    # A centre far outside the map has no edges at all.
    g = build_graph(torch.tensor([[100, 100]]), torch.tensor([0]), batch=1, height=20, width=30, window=15)
    assert g.num_pairs == 0


def test_batched_graph_keeps_streams_apart_and_has_no_intra_frame_edges() -> None:
    centres = torch.tensor([[5, 5], [5, 5], [2, 3]])
    batch_idx = torch.tensor([0, 1, 1])
    g = build_graph(centres, batch_idx, batch=2, height=10, width=12, window=3)
    hw = 10 * 12
    img_of_pixel = g.pixel // hw
    assert torch.equal(img_of_pixel, batch_idx[g.tracklet])  # each tracklet only sees its own image
    assert g.num_pairs == 9 + 9 + 9
    src, dst = g.directed_edges()
    n_pix = g.num_pixels
    is_trk = lambda i: i >= n_pix  # noqa: E731
    # Every directed edge joins a pixel and a tracklet: none pixel-pixel, none tracklet-tracklet.
    assert bool((is_trk(src) ^ is_trk(dst)).all())
    assert src.numel() == 2 * g.num_pairs


def test_tracklet_centres_floor_box_centre_over_stride() -> None:
    boxes = torch.tensor([[10.0, 20.0, 30.0, 61.0], [0.0, 0.0, 3.0, 3.0]])
    assert tracklet_centres(boxes, 4).tolist() == [[5, 10], [0, 0]]
