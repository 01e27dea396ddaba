"""The one uint8-to-float image conversion every model family uses."""

from __future__ import annotations

import numpy as np
import torch


def to_float_images(x, device: torch.device | str | None = None) -> torch.Tensor:
    """uint8 (..., H, W, 3), numpy or torch -> float32 (..., 3, H, W) in [0, 1] on ``device``.

    The uint8 tensor moves to the device first: a quarter of the bytes of the float one.
    """
    t = torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
    if device is not None:
        t = t.to(device, non_blocking=True)
    return t.movedim(-1, -3).float().div_(255.0)
