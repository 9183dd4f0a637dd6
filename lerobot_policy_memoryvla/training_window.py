"""How a training sample becomes a history window (docs/training_samples.md).

LeRobot loads, for a sample at frame j of its episode, the frames ``config.observation_delta_indices``
(``memory_burn_in`` older frames that only fill the bank, then the ``memory_window`` frames of the window,
``memory_stride`` apart) and the actions of one chunk per supervised frame. ``training_windows`` turns that
batch into what the loss needs: the frames (augmented once per window), which of them are real, their
memory timesteps (frame index in the episode / memory_stride: the model-call count at inference), the
target chunks and the loss weight of each supervised frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torchvision.transforms.v2.functional as TF
from lerobot.utils.constants import ACTION
from torch import Tensor
from torchvision.transforms import RandomResizedCrop

from .configuration_memoryvla import AUGMENT_CROP_AREA, MemoryVLAConfig
from .validation import check_finite


@dataclass(frozen=True)
class TrainingWindows:
    """B samples as history windows; F = memory_burn_in + memory_window frames, S supervised frames."""

    images: Tensor  # [B, F, 3, H, W] in [0, 1], burn-in frames first, augmented when training
    valid: Tensor  # [B, F] bool, False for padding before the episode start
    timesteps: Tensor  # [B, F] memory timesteps
    chunks: Tensor  # [B, S, T, A] target chunk of each supervised frame
    chunk_pad: Tensor  # [B, S, T] bool, True where the chunk runs past the episode's end
    weights: Tensor  # [B, S] loss weight of each supervised frame (see frame_loss_weights)
    episodes_known: bool  # False: the weights are each window's mean, not by frame (see loss_weights)


def chunk_index_table(config: MemoryVLAConfig) -> list[list[int]]:
    """For each supervised frame, the positions of its chunk's actions in the loaded action axis."""
    position = {offset: i for i, offset in enumerate(config.action_delta_indices)}
    return [[position[o + j] for j in range(config.chunk_size)] for o in config.supervised_offsets]


def episode_table(episode_index, first_index, length) -> Tensor:
    """[E, 2] (global index of the first frame, number of frames) by episode index, -1 for absent ones,
    from the dataset's episode metadata."""
    episode_index = torch.as_tensor(episode_index, dtype=torch.long)
    table = torch.full((int(episode_index.max()) + 1, 2), -1, dtype=torch.long)
    table[episode_index] = torch.stack(
        [torch.as_tensor(first_index, dtype=torch.long), torch.as_tensor(length, dtype=torch.long)], 1
    )
    return table


def episode_rows(episodes: Tensor | None, batch: dict[str, Tensor]) -> Tensor | None:
    """[B, 2] (first index, length) of each sample's episode from the ``episode_table``, or None without
    the table or without the batch's ``index``/``episode_index``."""
    if episodes is None or "episode_index" not in batch or "index" not in batch:
        return None
    episode = batch["episode_index"].reshape(-1).long().to(episodes.device)  # [B]
    rows = episodes[episode.clamp(0, episodes.shape[0] - 1)]  # [B, 2]
    known = (episode >= 0) & (episode < episodes.shape[0]) & (rows[:, 1] > 0)  # [B]
    if not known.all():
        bad = int(episode[~known][0])
        raise KeyError(
            f"episode_index {bad} is not among the {int((episodes[:, 1] > 0).sum())} episodes the policy "
            "was given (set_episodes / the dataset metadata): the batch comes from another dataset."
        )
    return rows


def frame_index(batch: dict[str, Tensor], rows: Tensor | None, fps: float | None) -> Tensor:
    """[B] the sample's frame index in its episode: global index minus the episode's first index when the
    episodes are known (``rows``), else timestamp x fps (timestamps must then restart at 0 per episode)."""
    if rows is not None:
        return (batch["index"].reshape(-1).to(rows.device) - rows[:, 0]).double()
    if "timestamp" not in batch:
        raise KeyError(
            "Training batch has neither 'index' + 'episode_index' (with the dataset's episodes) nor "
            "'timestamp': the memory timesteps need the frame index."
        )
    if fps is None:
        raise ValueError("`fps` is unknown: build the policy with dataset_meta or set --policy.fps.")
    exact = batch["timestamp"].double() * fps  # [B]
    frame = torch.round(exact)
    worst = int((exact - frame).abs().argmax())
    if abs(float(exact[worst] - frame[worst])) > 0.1:
        raise ValueError(
            f"Timestamp {float(batch['timestamp'][worst]):.4f} s x fps {fps} = "
            f"{float(exact[worst]):.3f} is not a whole frame: `fps` does not match the dataset's."
        )
    return frame


def memory_timesteps(frame: Tensor, config: MemoryVLAConfig) -> Tensor:
    """[B, F] memory timesteps of the loaded frames (burn-in, then window) of samples at frame ``frame``
    [B]: the frame index in the episode / memory_stride, the model-call count at inference."""
    offsets = torch.tensor(config.observation_delta_indices, device=frame.device, dtype=frame.dtype)  # [F]
    return ((frame[:, None] + offsets) / config.memory_stride).float()


def augment_windows(images: Tensor, scope: str = "window") -> Tensor:
    """The paper's training augmentation, drawn once per window and applied to all of its frames
    (``scope="window"``) or drawn for every frame (``scope="frame"``).

    Random resized crop of 90% of the area (aspect 1; evaluation takes the centre crop of that area),
    additive brightness +-0.2, contrast and saturation x[0.8, 1.2], hue +-0.05, in this order.
    images: [B, W, 3, H, W] in [0, 1].
    """
    if scope == "frame":  # every frame a window of its own
        return augment_windows(images.flatten(0, 1)[:, None]).view_as(images)
    size = list(images.shape[-2:])
    out = []
    for window in images:  # [W, 3, H, W]
        top, left, height, width = RandomResizedCrop.get_params(
            window, scale=(AUGMENT_CROP_AREA, AUGMENT_CROP_AREA), ratio=(1.0, 1.0)
        )
        x = TF.resized_crop(window, top, left, height, width, size, antialias=True)
        x = (x + torch.empty(()).uniform_(-0.2, 0.2).item()).clamp(0, 1)
        x = TF.adjust_contrast(x, torch.empty(()).uniform_(0.8, 1.2).item())
        x = TF.adjust_saturation(x, torch.empty(()).uniform_(0.8, 1.2).item())
        x = TF.adjust_hue(x, torch.empty(()).uniform_(-0.05, 0.05).item())
        out.append(x)
    return torch.stack(out)


def frame_loss_weights(
    frame: Tensor, length: Tensor, supervised_offsets: list[int], mean_length: float | None = None
) -> Tensor:
    """[B, S] loss weight of each supervised frame of B windows that end at frame ``frame`` [B] of
    episodes of ``length`` [B] frames (the window's ``supervised_offsets``, <= 0, relative to its end).

    Windows end at uniformly sampled frames, so frame j of an episode of n frames is supervised by the
    windows ending at j - o for the offsets o with j - o < n: ``count(j)`` of them, W mid-episode but fewer
    near the episode's end. Weighting it by 1 / count(j) gives every frame the same total weight, 1 (the
    sum over the windows that hold it), and a sample's weights sum to 1 on average. With ``mean_length``,
    each weight is also scaled by mean_length / n: every episode then has the same total weight instead.
    Padding slots before the episode start (j < 0) get 0.
    """
    offsets = torch.tensor(supervised_offsets, device=frame.device, dtype=frame.dtype)  # [S]
    j = frame[:, None] + offsets  # [B, S] the supervised frames
    count = ((j[:, :, None] - offsets) < length[:, None, None]).sum(-1)  # [B, S], >= 1 for real frames
    weight = torch.where(j >= 0, 1.0 / count.clamp(min=1), 0.0)  # [B, S]
    if mean_length is not None:
        weight = weight * (mean_length / length[:, None])
    return weight.float()


def loss_weights(
    config: MemoryVLAConfig, frame: Tensor, rows: Tensor | None, episodes: Tensor | None, valid: Tensor
) -> Tensor:
    """[B, S] weights of the supervised frames (``frame_loss_weights`` by ``config.loss_weighting``);
    without the episodes (``rows``), the real supervised frames (``valid`` [B, S]) are averaged."""
    if rows is not None:
        mean_length = None
        if config.loss_weighting == "episodes":
            known = episodes[:, 1]
            mean_length = float(known[known > 0].float().mean())
        lengths = rows[:, 1].to(frame.dtype)
        return frame_loss_weights(frame, lengths, config.supervised_offsets, mean_length).to(valid.device)
    return valid.float() / valid.float().sum(1, keepdim=True).clamp(min=1)


def training_windows(
    config: MemoryVLAConfig,
    batch: dict[str, Tensor],
    images: Tensor,
    episodes: Tensor | None,
    chunk_index: Tensor,
    augment: bool,
) -> TrainingWindows:
    """The history windows of a training batch. ``images``: the checked camera entry of the batch,
    [B, F, 3, H, W] (or [B, 3, H, W] for a one-frame window); ``episodes``: the ``episode_table`` of the
    dataset, if known; ``chunk_index``: ``chunk_index_table(config)`` as a tensor."""
    key, H, W = config.camera_key, config.memory_burn_in, config.memory_window
    if images.ndim == 4:
        images = images[:, None]
    if images.ndim != 5:
        raise ValueError(
            f"Camera {key!r} must be [B, frames, 3, H, W] in training, got {tuple(images.shape)}."
        )
    B, F = images.shape[:2]
    if F != H + W:
        raise ValueError(
            f"{key!r} has {F} frames per sample but the policy loads {H + W} (memory_burn_in {H} + "
            f"memory_window {W}); build the dataset with the policy's delta indices."
        )
    pad_key = f"{key}_is_pad"
    pad = batch[pad_key].reshape(B, F) if pad_key in batch else torch.zeros(B, F, dtype=torch.bool)
    valid = ~pad.to(images.device)  # [B, F]
    if augment:
        images = augment_windows(images, config.augment_scope)
    rows = episode_rows(episodes, batch)
    frame = frame_index(batch, rows, config.fps).to(images.device)  # [B]

    if ACTION not in batch:
        raise KeyError(f"The training batch has no {ACTION!r}; it has {sorted(batch)}.")
    actions = batch[ACTION]  # [B, T_loaded, A]
    check_finite(actions, ACTION, batch)
    action_pad = batch.get(f"{ACTION}_is_pad", torch.zeros(actions.shape[:2], dtype=torch.bool))
    if config.action_padding == "neutral":  # the preprocessor filled them: supervise every step
        action_pad = torch.zeros_like(action_pad)
    supervised = [H + k for k in config.supervised_positions]  # in the loaded frames
    weights = loss_weights(config, frame, rows, episodes, valid[:, supervised])
    return TrainingWindows(
        images=images,
        valid=valid,
        timesteps=memory_timesteps(frame, config),  # [B, F]
        chunks=actions[:, chunk_index],  # [B, S, T, A]
        chunk_pad=action_pad.to(actions.device)[:, chunk_index],  # [B, S, T]
        weights=weights,
        episodes_known=rows is not None,
    )
