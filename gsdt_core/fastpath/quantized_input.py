"""The int8 backbone's input straight from the frame's bytes: one table lookup per value instead of float32 scaling,
normalisation and quantization over the whole frame.

The int8 backbone's first operation quantizes ``(rgb / 255 - mean) / std`` per tensor to uint8. Each output value
depends only on one input byte and its channel, so the whole chain is a table of 256 x 3 bytes
(``QuantizedInput``), made once by running the float path itself on every byte value: the same bytes as the float
path to the bit, by construction (a test compares whole frames). Where the float path wrote four float32 passes
over the frame (scale, subtract, divide, quantize), this writes the uint8 input in one OpenCV lookup (``cv2.LUT``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from gsdt_core.fastpath.build import letterbox_area, letterbox_into
from gsdt_core.letterbox import Letterbox, PreparedFrame

ByteQuantizer = Callable[[Tensor], Tensor]


@dataclass(frozen=True, eq=False)
class QuantizedInput:
    """What the int8 backbone's input quantization makes of each byte of a letterboxed RGB frame.

    Attributes:
        table: ``[256, 1, 3]`` uint8: ``table[v, 0, c]`` is the quantized value of byte ``v`` in channel ``c``
            (R, G, B), the layout ``cv2.LUT`` takes for a 3-channel image.
        pad: ``[3]`` uint8, the quantized grey of the letterbox's padding (``gsdt_core.letterbox.PAD_VALUE``).
        scale, zero_point: the per-tensor quantization (quint8) the values are in.
    """

    table: np.ndarray
    pad: np.ndarray
    scale: float
    zero_point: int

    @classmethod
    def from_float_path(cls, quantize: ByteQuantizer, scale: float, zero_point: int) -> QuantizedInput:
        """The table of ``quantize``, the float path from the network input to the backbone's quint8 input:
        ``[1, 3, h, w]`` float32 RGB in [0, 1] (channels-last) -> the quint8 tensor. It is run once on every
        byte value, scaled to [0, 1] as ``letterbox_into`` scales a frame, and once on the padding's grey."""
        values = np.arange(256, dtype=np.uint8)
        probe = np.empty((1, 2, 256, 3), dtype=np.float32)  # row 0: every byte in every channel; row 1: the grey
        letterbox_into(_bytes_frame(np.stack([values] * 3, axis=-1)[None], pad_rows=1), probe[0])
        out = quantize(torch.from_numpy(probe).permute(0, 3, 1, 2))  # [1, 3, 2, 256] channels-last
        if not out.is_quantized or out.dtype != torch.quint8:
            raise ValueError(f"the input quantization must give quint8, it gave {out.dtype}")
        if (out.q_scale(), out.q_zero_point()) != (scale, zero_point):
            raise ValueError(f"the input quantization gave scale {out.q_scale()}, zero point {out.q_zero_point()}; "
                             f"expected {scale}, {zero_point}")
        q = out.int_repr().permute(0, 2, 3, 1).numpy()  # [1, 2, 256, 3]
        pad = q[0, 1, 0].copy()
        if not (q[0, 1] == pad).all():
            raise ValueError("the padding's grey did not quantize to one value per channel")
        return cls(np.ascontiguousarray(q[0, 0].reshape(256, 1, 3)), pad, float(scale), int(zero_point))

    def letterbox_into(self, frame: np.ndarray | PreparedFrame, out: np.ndarray) -> Letterbox:
        """Letterbox ``frame`` ([H, W, 3] BGR uint8, or one already resized by ``prepare_frame``) into ``out``
        ([th, tw, 3] uint8, written): the quantized values of ``gsdt_core.fastpath.letterbox_into``'s float32 ones
        (RGB, the same resize and padding)."""
        if out.dtype != np.uint8 or out.ndim != 3 or out.shape[2] != 3:
            raise ValueError(f"expected a [th, tw, 3] uint8 buffer, got {out.dtype} {out.shape}")
        frame, area = letterbox_area(frame, out, self.pad)
        if area.flags.c_contiguous:  # no side bands: OpenCV writes the rows in place
            cv2.LUT(frame.rgb, self.table, dst=area)
        else:
            area[...] = cv2.LUT(frame.rgb, self.table)
        return frame.letterbox

    def tensor(self, host: np.ndarray) -> Tensor:
        """``host`` [B, H, W, 3] uint8 (``letterbox_into``'s values) as the backbone's quint8 input
        ``[B, 3, H, W]``, channels-last, sharing its memory."""
        if host.dtype != np.uint8 or host.ndim != 4 or host.shape[3] != 3:
            raise ValueError(f"expected a [B, H, W, 3] uint8 batch, got {host.dtype} {host.shape}")
        raw = torch.from_numpy(host).permute(0, 3, 1, 2)  # channels-last view [B, 3, H, W]
        return torch._make_per_tensor_quantized_tensor(raw, self.scale, self.zero_point)


def _bytes_frame(rgb: np.ndarray, pad_rows: int) -> PreparedFrame:
    """``rgb`` [1, 256, 3] placed at the top of a frame ``pad_rows`` rows taller (the rest is the letterbox's
    padding, ``PAD_VALUE``), as a ``PreparedFrame`` that needs no resize: so that the table is made by
    ``letterbox_into`` itself."""
    height, width = rgb.shape[0] + pad_rows, rgb.shape[1]
    lb = Letterbox(ratio=1.0, pad_x=0.0, pad_y=0.0, orig_width=width, orig_height=rgb.shape[0])
    return PreparedFrame(rgb, lb, 0, 0, width, height)
