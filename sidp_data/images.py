"""Image geometry shared by import and training: NavDP's letterbox and what it does to K."""

from __future__ import annotations

import numpy as np


def letterbox_geometry(h: int, w: int, side: int) -> tuple[float, int, int, int, int]:
    """(scale, new_h, new_w, top, left) of fitting an h x w image into side x side, centred."""
    scale = side / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    return scale, nh, nw, (side - nh) // 2, (side - nw) // 2


def letterbox(images: np.ndarray, side: int, *, nearest: bool = False) -> np.ndarray:
    """(..., h, w, c) or (..., h, w) -> (..., side, side[, c]): resize keeping the aspect
    ratio (area filter; nearest for depth, so no depth is invented at edges), pad with 0."""
    import cv2

    has_c = images.ndim >= 3 and images.shape[-1] in (1, 3, 4)
    h, w = images.shape[-3:-1] if has_c else images.shape[-2:]
    tail = images.shape[-3:] if has_c else images.shape[-2:]
    lead = images.shape[: images.ndim - len(tail)]
    flat = images.reshape((-1,) + tail)
    scale, nh, nw, top, left = letterbox_geometry(h, w, side)
    out = np.zeros((flat.shape[0], side, side) + tail[2:], images.dtype)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    for i, img in enumerate(flat):
        out[i, top:top + nh, left:left + nw] = cv2.resize(img, (nw, nh), interpolation=interp).reshape((nh, nw) + tail[2:])
    return out.reshape(lead + out.shape[1:])


def letterbox_K(K: np.ndarray, h: int, w: int, side: int) -> np.ndarray:
    """Intrinsics of the letterboxed image. With pixel centres at integer coordinates,
    a resize by s maps u to s (u + 0.5) - 0.5; the pad shifts by (left, top)."""
    scale, nh, nw, top, left = letterbox_geometry(h, w, side)
    sx, sy = nw / w, nh / h  # exact per-axis scales after rounding
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = sx * (K[0, 2] + 0.5) - 0.5 + left
    K2[1, 2] = sy * (K[1, 2] + 0.5) - 0.5 + top
    return K2
