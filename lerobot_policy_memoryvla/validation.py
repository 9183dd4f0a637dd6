"""Input checks shared by the processors and the policy: each failure names the key, what was expected
and what was received, so that a malformed observation or a corrupt training batch stops with a readable
message instead of a shape error deep inside a backbone (or, worse, a finite but meaningless action)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

# Values a little outside [0, 1] come from interpolation; anything beyond this is another scale.
_RANGE_TOLERANCE = 1e-3


def check_camera_image(image, key: str, ndim: int | None = None) -> None:
    """Checks that ``image`` is a float RGB tensor [..., 3, H, W] with finite values in [0, 1].

    ``ndim``: the exact number of dimensions required (4 at inference, 5 for training windows).
    """
    if not isinstance(image, Tensor):
        raise TypeError(f"Camera {key!r} must be a torch.Tensor [..., 3, H, W], got {type(image).__name__}.")
    shape = tuple(image.shape)
    if ndim is not None and image.ndim != ndim:
        layout = {4: "[B, 3, H, W] (one frame per env row)", 5: "[B, W, 3, H, W] (a history window)"}
        raise ValueError(f"Camera {key!r} must be {layout.get(ndim, f'{ndim}-D')}, got shape {shape}.")
    if image.ndim < 3 or shape[-3] != 3:
        hint = (
            " It looks channel-last (HWC): permute it to channel-first (CHW)."
            if image.ndim >= 3 and shape[-1] == 3
            else ""
        )
        raise ValueError(f"Camera {key!r} must be RGB channel-first [..., 3, H, W], got shape {shape}.{hint}")
    if image.dtype == torch.uint8:
        raise TypeError(
            f"Camera {key!r} is uint8 (0-255); the policy expects float in [0, 1]. The MemoryVLA "
            "preprocessor converts uint8 images: run it, or divide by 255."
        )
    if not image.is_floating_point():
        raise TypeError(f"Camera {key!r} must be a float tensor in [0, 1], got dtype {image.dtype}.")
    if image.numel() == 0:
        raise ValueError(f"Camera {key!r} is empty (shape {shape}).")
    low, high = torch.aminmax(image.detach().float())
    low, high = low.item(), high.item()  # one host sync; NaN and inf propagate into min/max
    if not (math.isfinite(low) and math.isfinite(high)):
        bad = int((~torch.isfinite(image)).sum())
        raise ValueError(f"Camera {key!r} holds {bad} NaN/inf values (shape {shape}).")
    if low < -_RANGE_TOLERANCE or high > 1 + _RANGE_TOLERANCE:
        hint = " It looks like 0-255 values: divide by 255." if high > 2 else ""
        raise ValueError(
            f"Camera {key!r} must hold values in [0, 1], got values in [{low:.3g}, {high:.3g}].{hint}"
        )


def check_finite(tensor: Tensor, key: str, batch: dict | None = None) -> None:
    """Raises when ``tensor`` [B, ...] holds NaN or inf, naming the key and the offending samples
    (their dataset ``index`` and ``episode_index`` when the batch has them): never train on them."""
    finite = torch.isfinite(tensor).flatten(1).all(1)  # [B]
    if bool(finite.all()):
        return
    rows = (~finite).nonzero().squeeze(1).tolist()
    where = f"batch rows {rows}"
    for name in ("index", "episode_index"):
        if batch is not None and isinstance(batch.get(name), Tensor):
            where += f", {name} {batch[name].reshape(-1)[rows].tolist()}"
    raise ValueError(
        f"{key!r} holds NaN/inf values in {len(rows)} of {tensor.shape[0]} samples ({where}); training "
        "stops rather than learn from them. Fix or drop those frames in the dataset."
    )
