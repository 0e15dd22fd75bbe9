import numpy as np
import pytest
import torch

from gsdt_core.decode import decode, window_max
from gsdt_core.letterbox import letterbox_image


def test_decode_recovers_known_boxes_from_a_synthetic_heatmap() -> None:
    h, w, d = 16, 20, 8
    hm = torch.full((1, 1, h, w), -10.0)
    wh = torch.zeros(1, 2, h, w)
    reg = torch.zeros(1, 2, h, w)
    emb = torch.randn(1, d, h, w)
    # Two objects: centre cells (5, 4) and (12, 10), offsets, sizes (in feature-map pixels).
    objects = [((5, 4), (0.25, 0.5), (4.0, 8.0), 0.9), ((12, 10), (0.0, 0.75), (2.0, 6.0), 0.7)]
    for (x, y), (ox, oy), (bw, bh), s in objects:
        hm[0, 0, y, x] = float(np.log(s / (1 - s)))
        hm[0, 0, y, x + 1] = float(np.log(0.5 / 0.5))  # a weaker neighbour, suppressed by the 3x3 NMS
        reg[0, :, y, x] = torch.tensor([ox, oy])
        wh[0, :, y, x] = torch.tensor([bw, bh])
    det = decode({"hm": hm, "wh": wh, "reg": reg, "id": emb}, k=4, down_ratio=4)
    assert det.scores.shape == (1, 4) and det.boxes.shape == (1, 4, 4) and det.embeddings.shape == (1, 4, d)
    torch.testing.assert_close(det.scores[0, :2], torch.tensor([0.9, 0.7]))
    # Box = ((x + ox) +- w/2, (y + oy) +- h/2) * 4.
    torch.testing.assert_close(det.boxes[0, 0],
                               torch.tensor([(5.25 - 2) * 4, (4.5 - 4) * 4, (5.25 + 2) * 4, (4.5 + 4) * 4]))
    torch.testing.assert_close(det.boxes[0, 1],
                               torch.tensor([(12 - 1) * 4, (10.75 - 3) * 4, (12 + 1) * 4.0, (10.75 + 3) * 4]))
    assert float(det.scores[0, 2]) < 0.01  # the neighbours at 0.5 were suppressed
    torch.testing.assert_close(det.embeddings[0, 0], torch.nn.functional.normalize(emb[0, :, 4, 5], dim=0))


def test_letterbox_round_trip_to_original_pixels() -> None:
    img = np.zeros((480, 640, 3), dtype=np.uint8)
    chw, lb = letterbox_image(img, 1088, 608)
    assert chw.shape == (3, 608, 1088)
    assert abs(lb.ratio - 608 / 480) < 1e-9 and lb.pad_y == 0.0 and lb.pad_x == round((1088 - 811) / 2 - 0.1)
    assert abs(float(chw[0, 0, 0]) - 0.5) < 1e-6  # padding 127.5 / 255
    boxes = np.array([[10.0, 20.0, 110.0, 220.0]], dtype=np.float32)
    np.testing.assert_allclose(lb.to_original(lb.to_input(boxes)), boxes, atol=1e-3)


@pytest.mark.parametrize("kernel", [1, 3, 5])
def test_window_max_is_max_pool(kernel: int) -> None:
    torch.manual_seed(0)
    heat = torch.rand(2, 1, 13, 17)
    heat[0, 0, 0, :] = 2.0  # ties and border maxima
    expected = torch.nn.functional.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)
    assert torch.equal(window_max(heat, kernel), expected)
