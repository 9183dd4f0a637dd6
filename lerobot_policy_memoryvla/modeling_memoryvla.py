"""MemoryVLA as a LeRobot policy.

The Perceptual-Cognitive Memory Bank is recurrent policy state: one bank row per env, one memory step per
model call, cleared by ``reset()``. Training rebuilds the bank per sample from a history window of
``memory_window`` frames loaded through the delta indices, scanning the window with the same memory step
that inference uses.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from pathlib import Path

import torch
import torchvision.transforms.v2.functional as TF
from einops import repeat
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from safetensors import safe_open
from torch import Tensor, nn
from torchvision.transforms import RandomResizedCrop

from .action_expert import ActionExpert
from .cognition import DinoSigLIPBackbone, VisionLanguageCognition, build_featurizer, build_llm
from .configuration_memoryvla import AUGMENT_CROP_AREA, MemoryVLAConfig, chunk_index_table
from .distributed import (
    fp32_fsdp_reductions_and_buffers,
    lazy_parameters,
    loads_weights_elsewhere,
    materialise_lazily,
)
from .ensemble import EnsembleState
from .hub import checkpoint_file, model_card, read_eval_info
from .memory import MemoryState, PerceptualCognitiveMemory
from .processor_memoryvla import check_saved_processors
from .validation import check_camera_image, check_finite

# What each starting-point field of the config initialises (state-dict prefixes of the policy). The VLM
# includes the SE bottleneck: trained in a MemoryVLA checkpoint, the converter's own init in a CogACT or
# OpenVLA conversion (which has none), so a converted starting point changes nothing there.
_STARTING_POINTS = {
    "pretrained_vlm": ("model.cognition.",),
    "pretrained_action_expert": ("model.action_expert.",),
}
_HUB_KWARGS = ("revision", "cache_dir", "force_download", "proxies", "token", "local_files_only")
# The first weight that depends on the action size: Linear(action_dim -> hidden) of the DiT.
_ACTION_INPUT_WEIGHT = "model.action_expert.net.x_embedder.weight"


def _check_weights_file(path: Path, config: MemoryVLAConfig) -> None:
    """Reads only the header of ``model.safetensors``: readable and complete, and its action layers have
    the config's action size (a mismatch otherwise surfaces as a list of size errors of the load)."""
    try:
        with safe_open(path, "pt") as f:
            names = set(f.keys())
            action_in = (
                f.get_slice(_ACTION_INPUT_WEIGHT).get_shape() if _ACTION_INPUT_WEIGHT in names else None
            )
    except Exception as error:  # safetensors raises its own error type for every kind of damage
        raise ValueError(
            f"{path} ({path.stat().st_size} bytes) is not a readable safetensors file, truncated or corrupt "
            f"({error}); copy or download it again."
        ) from error
    if action_in is None:
        raise KeyError(f"{path} has no {_ACTION_INPUT_WEIGHT!r}: it is not a MemoryVLA policy's weights.")
    if action_in[1] != config.action_dim:
        raise ValueError(
            f"{path} predicts {action_in[1]}-D actions, but output_features['action'] asks for "
            f"{config.action_dim}-D (make_policy takes it from the env or dataset): the checkpoint was "
            "trained for another action space."
        )


class MemoryVLA(nn.Module):
    """The network: cognition -> PCMB -> action expert."""

    def __init__(self, config: MemoryVLAConfig, load_pretrained_weights: bool = False):
        super().__init__()
        # Backbone and LLM weights from timm / the hub, unless a converted VLM replaces them afterwards.
        load = load_pretrained_weights and config.pretrained_vlm is None
        vision = DinoSigLIPBackbone(
            build_featurizer(config.dino_backbone, config.dino_kwargs, config.dino_weights if load else None),
            build_featurizer(
                config.siglip_backbone, config.siglip_kwargs, config.siglip_weights if load else None
            ),
        )
        llm = build_llm(config.llm_config, config.llm_name_or_path if load else None)
        if config.gradient_checkpointing:
            llm.gradient_checkpointing_enable()
        if config.vision_gradient_checkpointing:
            for featurizer in (vision.dino_featurizer, vision.siglip_featurizer):
                featurizer.set_grad_checkpointing(True)
        self.cognition = VisionLanguageCognition(
            vision, llm, config.perceptual_dim, config.perceptual_squeeze_dim
        )
        self.memory = PerceptualCognitiveMemory.from_config(config, self.cognition.num_perceptual_tokens)
        self.action_expert = ActionExpert.from_config(config)
        vision.requires_grad_(not config.freeze_vision_backbones)
        llm.requires_grad_(not config.freeze_llm)

    def window_loss(
        self,
        p: Tensor,
        c: Tensor,
        t: Tensor,
        valid: Tensor,
        chunks: Tensor,
        chunk_pad: Tensor,
        supervised: list[int],
        state: MemoryState | None = None,
        **noise,
    ) -> Tensor:
        """Diffusion loss of the supervised frames of B history windows of W frames.

        The bank starts empty (or at ``state``, the bank a burn-in built) and is built in temporal order;
        each frame reads the entries of the frames before it (written detached unless
        ``memory_entry_gradient``), exactly as W successive inference calls would (the memory's
        ``forward``: the inference memory step over the frames, or all frames at once when the bank starts
        empty and cannot consolidate within the window).

        Args:
            p: [B, W, N_p, d_p] and c: [B, W, 1, d_c] working-memory tokens of every frame.
            t: [B, W] memory timesteps.  valid: [B, W] bool, False for padding before the episode start.
            chunks: [B, S, T, A] target chunk of each supervised frame, chunk_pad: [B, S, T] bool.
            supervised: the S window positions that get a loss.
            noise: optional ``noise``/``timesteps``/``drop`` draws for ``ActionExpert.loss`` ([R, B*S, ...]).
        Returns:
            [B, S] loss per supervised frame (0 for padded ones).
        """
        B = valid.shape[0]
        fused_p, fused_c, _ = self.memory(state, p, c, t, valid, frames=supervised)  # [B, S, ...]
        fused_p, fused_c = fused_p.flatten(0, 1), fused_c.flatten(0, 1)  # [B*S, ...]
        # The action expert sees real frames only; padded slots before the episode start get loss 0.
        real = valid[:, supervised].flatten().nonzero().squeeze(1)  # [S'] of B*S
        loss = self.action_expert.loss(
            fused_p.index_select(0, real),
            fused_c.index_select(0, real),
            chunks.flatten(0, 1).index_select(0, real),
            chunk_pad.flatten(0, 1).index_select(0, real),
            **{name: draw.index_select(1, real) for name, draw in noise.items()},
        )  # [S']
        return (
            loss.new_zeros(B * len(supervised)).index_copy(0, real, loss).view(B, len(supervised))
        )  # [B, S]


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


class MemoryVLAPolicy(PreTrainedPolicy):
    config_class = MemoryVLAConfig
    name = "memoryvla"

    def __init__(
        self,
        config: MemoryVLAConfig,
        dataset_stats: dict | None = None,
        dataset_meta=None,
        load_pretrained_weights: bool = True,
        **kwargs,
    ):
        """Build the policy; ``load_pretrained_weights`` loads the backbone/LLM weights named by the
        config (False when the weights come from a MemoryVLA checkpoint instead)."""
        if not isinstance(config, MemoryVLAConfig):
            raise TypeError(
                f"MemoryVLAPolicy needs a MemoryVLAConfig, got {type(config).__name__} "
                f"(policy type {getattr(config, 'type', None)!r})."
            )
        super().__init__(config)
        config.validate_features()
        if dataset_meta is not None:
            if config.fps is None:
                config.fps = float(dataset_meta.fps)
            elif not math.isclose(config.fps, dataset_meta.fps):
                raise ValueError(
                    f"`fps` is {config.fps} but the dataset records at {dataset_meta.fps} fps: memory timesteps "
                    f"(frame index / memory_stride) would count in another unit than the model calls at "
                    f"inference. Set --policy.fps={dataset_meta.fps} and choose `memory_stride` as the "
                    "dataset frames between two model calls."
                )
        self.config = config
        fp32_fsdp_reductions_and_buffers()  # before lerobot-train's accelerator.prepare wraps the policy
        # Ranks that get their weights from rank 0 (FSDP, RAM-efficient loading) build placeholders and
        # read no weights themselves.
        placeholders = loads_weights_elsewhere()
        load_pretrained_weights = load_pretrained_weights and not placeholders
        with lazy_parameters() if placeholders else contextlib.nullcontext():
            self.model = MemoryVLA(config, load_pretrained_weights=load_pretrained_weights)
        if placeholders:
            materialise_lazily(self.model)
        # [E, 2] (first dataset index, length) per episode index: frame indices and loss weights in training.
        self.register_buffer("_episodes", None, persistent=False)
        self._warned_unweighted = False
        episodes = getattr(dataset_meta, "episodes", None)
        if episodes is not None:
            self.set_episodes(episodes["episode_index"], episodes["dataset_from_index"], episodes["length"])
        if load_pretrained_weights:
            self._load_starting_points()
        if config.compile_model:  # in place: parameter names and checkpoints stay the same
            for module in (
                self.model.action_expert.net,
                self.model.memory.per_mem_bank,
                self.model.memory.cog_mem_bank,
            ):
                if module is not None:
                    module.compile(dynamic=True)
        self.register_buffer("_chunk_index", torch.tensor(chunk_index_table(config)), persistent=False)
        self._clear_state()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: MemoryVLAConfig | None = None, **kwargs):
        """Load a checkpoint (local folder or hub id), checked before the network is built: the config is
        a MemoryVLA one, ``model.safetensors`` is complete and predicts the config's action size (which
        ``make_policy`` sets from the env), and the saved processors hold every step the policy needs."""
        # All weights are in the checkpoint: do not fetch the backbones again, and load strictly.
        kwargs.setdefault("load_pretrained_weights", False)
        kwargs.setdefault("strict", True)
        hub = {k: kwargs[k] for k in _HUB_KWARGS if k in kwargs}
        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub)
        if not isinstance(config, MemoryVLAConfig):
            raise TypeError(
                f"{pretrained_name_or_path} holds a {getattr(config, 'type', type(config).__name__)!r} policy, "
                "not a MemoryVLA one; load it with its own policy class (lerobot's make_policy picks it)."
            )

        def resolve(filename: str) -> Path | None:
            return checkpoint_file(pretrained_name_or_path, filename, **hub)

        weights = resolve(SAFETENSORS_SINGLE_FILE)
        if weights is None:
            raise FileNotFoundError(f"{pretrained_name_or_path} has no {SAFETENSORS_SINGLE_FILE}.")
        _check_weights_file(weights, config)
        # lerobot-train hands the dataset's statistics over and replaces the saved ones with them.
        check_saved_processors(config, resolve, require_action_stats=kwargs.get("dataset_stats") is None)
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        if loads_weights_elsewhere():  # FSDP syncs rank 0's weights into this rank's placeholders
            logging.info(
                "Local rank %s: weights come from rank 0, %s is not read.",
                os.environ.get("LOCAL_RANK"),
                model_file,
            )
            return model
        return super()._load_as_safetensor(model, model_file, map_location, strict)

    def _load_starting_points(self) -> None:
        """Initialises a fresh policy from converted checkpoints (``pretrained_vlm``,
        ``pretrained_action_expert``), one tensor at a time, every key and shape checked."""
        own = self.state_dict()
        for field, prefixes in _STARTING_POINTS.items():
            source = getattr(self.config, field)
            if source is None:
                continue
            try:
                weights = checkpoint_file(source, SAFETENSORS_SINGLE_FILE)
            except Exception as error:  # not a folder here, and no hub repository could be read
                raise FileNotFoundError(
                    f"`{field}` {source!r} is neither a local checkpoint folder nor a reachable hub repository; "
                    "make one with `python -m lerobot_policy_memoryvla.convert` (README: Start from pretrained weights)."
                ) from error
            if weights is None:
                raise FileNotFoundError(f"`{field}` {source!r} has no {SAFETENSORS_SINGLE_FILE}.")
            wanted = [k for k in own if k.startswith(prefixes)]
            with safe_open(weights, "pt") as f:
                available = set(f.keys())
                missing = [k for k in wanted if k not in available]
                if missing:
                    raise KeyError(f"`{field}` {source!r} lacks {len(missing)} tensors, e.g. {missing[:3]}.")
                for key in wanted:
                    shape = tuple(f.get_slice(key).get_shape())
                    if shape != tuple(own[key].shape):
                        raise ValueError(
                            f"`{field}` {source!r}: {key} has shape {shape}, this policy expects "
                            f"{tuple(own[key].shape)}; the sizes of the two configs differ."
                        )
                    with torch.no_grad():
                        own[key].copy_(f.get_tensor(key))
            logging.info("Initialised %d tensors (%s) from %s.", len(wanted), ", ".join(prefixes), source)
        if self.config.preset == "paper" and self.config.pretrained_vlm is None:
            logging.warning(
                "Building the paper preset from timm's ViTs and the base LLM: not the paper's starting point "
                "(OpenVLA-7B for LIBERO, CogACT-Large for Bridge/Fractal). Convert one with "
                "`python -m lerobot_policy_memoryvla.convert` and pass --policy.pretrained_vlm=<folder>."
            )

    def set_episodes(self, episode_index, first_index, length) -> None:
        """The training dataset's episodes (as in its metadata: episode index, global index of the first
        frame, number of frames), for the frame indices and the loss weights of ``loss_weighting``;
        ``make_policy`` passes them through ``dataset_meta``. Custom training loops call this themselves."""
        episode_index = torch.as_tensor(episode_index, dtype=torch.long)
        table = torch.full((int(episode_index.max()) + 1, 2), -1, dtype=torch.long)
        table[episode_index] = torch.stack(
            [torch.as_tensor(first_index, dtype=torch.long), torch.as_tensor(length, dtype=torch.long)], 1
        )
        device = next(self.parameters()).device
        self._episodes = table.to(device)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """Our card instead of LeRobot's template (which knows only in-tree policies); see ``hub.model_card``."""
        return model_card(
            self.config,
            repo_id=self.config.repo_id,
            dataset_repo_id=dataset_repo_id,
            steps=getattr(cfg, "steps", None),
            batch_size=getattr(cfg, "batch_size", None),
            license=license,
            tags=tags,
            eval_info=read_eval_info(getattr(cfg, "output_dir", None)),
        )

    # Recurrent state ----------------------------------------------------------------------------------

    def reset(self, env_ids: list[int] | Tensor | None = None) -> None:
        """Start new episodes: clear memory bank, action queue and timestep counter.

        ``env_ids``: rows to reset (the others keep their episodes going); None resets every row and
        forgets the batch size.
        """
        if env_ids is None or self._memory is None:
            self._clear_state()
            return
        rows = torch.zeros(self._calls.shape[0], dtype=torch.bool, device=self._calls.device)
        rows[torch.as_tensor(env_ids, dtype=torch.long, device=rows.device)] = True
        self._memory = self._memory.reset_rows(rows)
        self._calls = torch.where(rows, 0, self._calls)
        self._queue_pos = torch.where(rows, self.config.n_action_steps, self._queue_pos)
        if self._ensemble is not None:
            self._ensemble = self._ensemble.reset_rows(rows)

    def _clear_state(self) -> None:
        self._memory: MemoryState | None = None
        self._calls: Tensor | None = None  # [B] model calls since each row's reset
        self._action_queue: Tensor | None = None  # [B, n_action_steps, A]
        self._queue_pos: Tensor | None = None  # [B] next queued action; n_action_steps means empty
        self._ensemble: EnsembleState | None = None

    def drop_queued_actions(self) -> None:
        """Forget the queued actions (the next step queries the model) but keep the memory."""
        if self._queue_pos is not None:
            self._queue_pos = torch.full_like(self._queue_pos, self.config.n_action_steps)

    @property
    def memory_state(self) -> MemoryState | None:
        return self._memory

    def episode_state(self, rows: list[int] | Tensor | None = None) -> dict[str, Tensor]:
        """Tensors to resume the running episodes elsewhere: the banks and the call counters, of every row
        or of the rows ``rows`` (in that order).

        Queued actions are not included: a restored policy starts with a model call.
        """
        if self._memory is None:
            return {}
        memory, calls = self._memory, self._calls
        if rows is not None:
            index = torch.as_tensor(rows, dtype=torch.long, device=calls.device)
            memory, calls = memory.select_rows(index), calls.index_select(0, index)
        return {**memory.state_dict(), "calls": calls}

    def load_episode_state(self, state: dict[str, Tensor]) -> None:
        device = next(self.parameters()).device
        self.reset()
        if not state:
            return
        if "calls" not in state:
            raise KeyError(f"Episode state needs 'calls'; got keys {sorted(state)}.")
        state = {k: v.to(device).clone() for k, v in state.items()}
        self._calls = state.pop("calls")
        self._memory = MemoryState.from_state_dict(state)
        self._init_queues(self._calls.shape[0], device)

    def _init_queues(self, batch_size: int, device) -> None:
        A, n = self.config.action_dim, self.config.n_action_steps
        self._action_queue = torch.zeros(batch_size, n, A, device=device)
        self._queue_pos = torch.full((batch_size,), n, dtype=torch.long, device=device)
        if self.config.action_ensemble:
            self._ensemble = EnsembleState.empty(
                batch_size, self.config.ensemble_horizon, self.config.chunk_size, A, device=device
            )

    def _ensure_state(self, batch_size: int, device) -> None:
        if self._memory is None:
            self._memory = self.model.memory.empty_state(batch_size, device=device)
            self._calls = torch.zeros(batch_size, dtype=torch.long, device=device)
            self._init_queues(batch_size, device)
        elif self._calls.shape[0] != batch_size:
            raise ValueError(
                f"Batch size changed from {self._calls.shape[0]} to {batch_size} without reset(): the memory "
                "bank holds one row per env. Call policy.reset() before starting a new batch of episodes."
            )

    # Inference ----------------------------------------------------------------------------------------

    def _camera(self, batch: dict[str, Tensor], ndim: int | None) -> Tensor:
        """The model's camera image, checked (see ``check_camera_image``)."""
        key = self.config.camera_key
        if key not in batch:
            cameras = sorted(k for k in batch if k.startswith("observation.image"))
            raise KeyError(
                f"The batch has no camera {key!r} (the policy's image_key); it has {cameras}. Rename yours "
                "with --rename_map or set --policy.image_key."
            )
        check_camera_image(batch[key], key, ndim)
        return batch[key]

    def _encode(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        images = batch[self.config.camera_key]
        for key in (OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK):
            if key not in batch:
                raise KeyError(
                    f"Batch has no {key!r}: run the MemoryVLA preprocessor (prompt tokenizer) first."
                )
        return self.model.cognition(images, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK])

    def _inference_autocast(self, device: torch.device):
        """The config's autocast dtype on a GPU (bf16 for the paper and small presets), as in training;
        nothing on the CPU, where bf16 matmuls are slower."""
        if device.type != "cuda" or self.config.dtype == "float32":
            return contextlib.nullcontext()
        return torch.autocast("cuda", dtype=getattr(torch, self.config.dtype))

    @torch.no_grad()
    def _model_call(self, batch: dict[str, Tensor], rows: Tensor | None = None, noise: Tensor | None = None):
        """One model call for all rows, or for the rows ``rows`` only: a memory step and a sampled chunk.
        The camera has been checked by the caller."""
        images = batch[self.config.camera_key]
        self._ensure_state(images.shape[0], images.device)
        if rows is not None:
            keys = (self.config.camera_key, OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK)
            batch = {k: batch[k].index_select(0, rows) for k in keys}
        memory = self._memory if rows is None else self._memory.select_rows(rows)
        calls = self._calls if rows is None else self._calls.index_select(0, rows)
        with self._inference_autocast(images.device):
            p, c = self._encode(batch)
            p, c, memory = self.model.memory(memory, p[:, None], c[:, None], calls.float()[:, None])
            p, c = p[:, 0], c[:, 0]  # [B, N_p, d_p], [B, 1, d_c]; the bank stays fp32
            chunk = self.model.action_expert.sample(
                p,
                c,
                num_inference_steps=self.config.num_inference_steps,
                cfg_scale=self.config.cfg_scale,
                noise=noise,
            )  # [B or len(rows), T, A], fp32

        if rows is None:
            self._memory, self._calls = memory, calls + 1
        else:
            self._memory = self._memory.put_rows(rows, memory)
            self._calls = self._calls.index_copy(0, rows, calls + 1)
        return chunk

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """[B, chunk_size, A] normalised actions for the current observation; one memory step."""
        self._camera(batch, ndim=4)
        return self._model_call(batch, noise=kwargs.get("noise"))

    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """[B, A]: the next queued action; the model is called whenever a row's queue runs empty."""
        images = self._camera(batch, ndim=4)
        if self.config.action_ensemble:
            chunk = self._model_call(batch, noise=kwargs.get("noise"))
            action, self._ensemble = self._ensemble.step(chunk, self.config.ensemble_alpha)
            return action
        self._ensure_state(images.shape[0], images.device)
        n = self.config.n_action_steps
        empty = self._queue_pos >= n  # [B]
        if empty.any():
            rows = None if empty.all() else empty.nonzero().squeeze(1)
            chunk = self._model_call(batch, rows, noise=kwargs.get("noise"))[:, :n]  # [B', n, A]
            if rows is None:
                self._action_queue = chunk.to(self._action_queue.dtype)
            else:
                self._action_queue = self._action_queue.index_copy(
                    0, rows, chunk.to(self._action_queue.dtype)
                )
            self._queue_pos = torch.where(empty, 0, self._queue_pos)
        batch_index = torch.arange(self._queue_pos.shape[0], device=self._queue_pos.device)
        action = self._action_queue[batch_index, self._queue_pos]  # [B, A]
        self._queue_pos = self._queue_pos + 1
        return action

    # Training -----------------------------------------------------------------------------------------

    def _episode_rows(self, batch: dict[str, Tensor]) -> Tensor | None:
        """[B, 2] (first index, length) of each sample's episode, or None without the dataset's episodes."""
        if self._episodes is None or "episode_index" not in batch or "index" not in batch:
            return None
        episode = batch["episode_index"].reshape(-1).long().to(self._episodes.device)
        rows = self._episodes[episode.clamp(0, self._episodes.shape[0] - 1)]
        known = (episode >= 0) & (episode < self._episodes.shape[0]) & (rows[:, 1] > 0)  # [B]
        if not known.all():
            bad = int(episode[~known][0])
            raise KeyError(
                f"episode_index {bad} is not among the {int((self._episodes[:, 1] > 0).sum())} episodes the policy "
                "was given (set_episodes / the dataset metadata): the batch comes from another dataset."
            )
        return rows

    def _frame_index(self, batch: dict[str, Tensor], episodes: Tensor | None) -> Tensor:
        """[B] the sample's frame index in its episode: global index minus the episode's first index when
        the episodes are known, else timestamp x fps (timestamps must then restart at 0 per episode)."""
        if episodes is not None:
            return (batch["index"].reshape(-1).to(episodes.device) - episodes[:, 0]).double()
        if "timestamp" not in batch:
            raise KeyError(
                "Training batch has neither 'index' + 'episode_index' (with the dataset's episodes) nor "
                "'timestamp': the memory timesteps need the frame index."
            )
        if self.config.fps is None:
            raise ValueError("`fps` is unknown: build the policy with dataset_meta or set --policy.fps.")
        exact = batch["timestamp"].double() * self.config.fps  # [B]
        frame = torch.round(exact)
        worst = int((exact - frame).abs().argmax())
        if abs(float(exact[worst] - frame[worst])) > 0.1:
            raise ValueError(
                f"Timestamp {float(batch['timestamp'][worst]):.4f} s x fps {self.config.fps} = "
                f"{float(exact[worst]):.3f} is not a whole frame: `fps` does not match the dataset's."
            )
        return frame

    def _memory_timesteps(self, frame: Tensor) -> Tensor:
        """[B, F] memory timesteps of the loaded frames (burn-in, then window) of samples at frame ``frame``
        [B]: the frame index in the episode / memory_stride, the model-call count at inference."""
        offsets = torch.tensor(self.config.observation_delta_indices, device=frame.device, dtype=frame.dtype)
        return ((frame[:, None] + offsets) / self.config.memory_stride).float()

    def _loss_weights(self, frame: Tensor, episodes: Tensor | None, valid: Tensor) -> Tensor:
        """[B, S] weights of the supervised frames (see ``frame_loss_weights``); valid: [B, S]."""
        if episodes is not None:
            lengths = episodes[:, 1].to(frame.dtype)
            mean_length = None
            if self.config.loss_weighting == "episodes":
                known = self._episodes[:, 1]
                mean_length = float(known[known > 0].float().mean())
            return frame_loss_weights(frame, lengths, self.config.supervised_offsets, mean_length).to(
                valid.device
            )
        if not self._warned_unweighted and valid.shape[1] > 1:
            logging.warning(
                "The policy does not know the dataset's episodes (built without dataset_meta, or the batch "
                "lacks 'index'/'episode_index'): each window's frames are averaged, which weights an episode's "
                "first frames up to memory_window times more than its last. Call policy.set_episodes(...)."
            )
            self._warned_unweighted = True
        return valid.float() / valid.float().sum(1, keepdim=True).clamp(min=1)

    def _encode_frames(
        self, images: Tensor, valid: Tensor, batch: dict[str, Tensor]
    ) -> tuple[Tensor, Tensor]:
        """Working-memory tokens of B x F frames: p [B, F, N_p, d_p], c [B, F, 1, d_c]. Only real frames go
        through the VLM; padded slots (before the episode start) are neither written to the bank nor
        supervised, so their tokens are never read: they stay zero."""
        B, F = valid.shape
        real = valid.flatten().nonzero().squeeze(1)  # [R] indices into B*F
        p = images.new_zeros(B * F, self.model.cognition.num_perceptual_tokens, self.config.perceptual_dim)
        c = images.new_zeros(B * F, 1, self.model.cognition.cognitive_dim)
        if real.numel():
            tokens = repeat(batch[OBS_LANGUAGE_TOKENS], "b s -> (b f) s", f=F).index_select(0, real)  # [R, S]
            mask = repeat(batch[OBS_LANGUAGE_ATTENTION_MASK], "b s -> (b f) s", f=F).index_select(0, real)
            p_real, c_real = self.model.cognition(
                images.flatten(0, 1).index_select(0, real), tokens, mask
            )  # [R, N_p, d_p], [R, 1, d_c]
            p = p.to(p_real.dtype).index_copy(0, real, p_real)
            c = c.to(c_real.dtype).index_copy(0, real, c_real)
        return p.unflatten(0, (B, F)), c.unflatten(0, (B, F))

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean", **noise) -> tuple[Tensor, dict]:
        """Diffusion loss over history windows (see ``MemoryVLA.window_loss``), after the burn-in frames
        (``memory_burn_in``) filled the bank, each supervised frame weighted as ``loss_weighting`` says.

        ``reduction="none"`` returns the per-sample loss [B] (LeRobot's sample weighting).
        """
        key, H, W = self.config.camera_key, self.config.memory_burn_in, self.config.memory_window
        images = self._camera(batch, ndim=None)  # [B, H+W, 3, H, W] (or [B, 3, H, W] for one frame)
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
        if self.training and self.config.augment_images:
            images = augment_windows(images, self.config.augment_scope)
        episodes = self._episode_rows(batch)
        frame = self._frame_index(batch, episodes).to(images.device)  # [B]
        t = self._memory_timesteps(frame)  # [B, F]

        state = None
        if H:  # no gradients, no loss: the burn-in only fills the bank
            with torch.no_grad():
                p_h, c_h = self._encode_frames(images[:, :H], valid[:, :H], batch)
                state = self.model.memory.empty_state(B, device=p_h.device)
                *_, state = self.model.memory(state, p_h, c_h, t[:, :H], valid[:, :H], frames=[])
        p, c = self._encode_frames(images[:, H:], valid[:, H:], batch)  # [B, W, ...]

        if ACTION not in batch:
            raise KeyError(f"The training batch has no {ACTION!r}; it has {sorted(batch)}.")
        actions = batch[ACTION]  # [B, T_loaded, A]
        check_finite(actions, ACTION, batch)
        action_pad = batch.get(f"{ACTION}_is_pad", torch.zeros(actions.shape[:2], dtype=torch.bool))
        if self.config.action_padding == "neutral":  # the preprocessor filled them: supervise every step
            action_pad = torch.zeros_like(action_pad)
        chunks = actions[:, self._chunk_index]  # [B, S, T, A]
        chunk_pad = action_pad.to(actions.device)[:, self._chunk_index]  # [B, S, T]
        supervised = [self.config.window_offsets.index(o) for o in self.config.supervised_offsets]
        losses = self.model.window_loss(
            p, c, t[:, H:], valid[:, H:], chunks, chunk_pad, supervised, state=state, **noise
        )  # [B, S]
        weight = self._loss_weights(frame, episodes, valid[:, H:][:, supervised])  # [B, S]
        per_sample = (losses * weight).sum(1)  # [B]
        info = {"memory_frames": valid.float().sum(1).mean().item(), "vlm_frames": int(valid.sum())}
        if reduction == "none":
            return per_sample, info
        return per_sample.mean(), info

    def get_optim_params(self) -> list[dict]:
        """Parameter groups: vision backbones and LLM get their own learning rate when configured."""
        cognition = self.model.cognition
        groups = [
            (list(cognition.vision_backbone.parameters()), self.config.vision_lr),
            (list(cognition.llm.parameters()), self.config.llm_lr),
        ]
        grouped = {id(p) for params, _ in groups for p in params}
        groups.append(([p for p in self.parameters() if id(p) not in grouped], None))
        out = []
        for params, lr in groups:
            params = [p for p in params if p.requires_grad]
            if params:
                out.append({"params": params} if lr is None else {"params": params, "lr": lr})
        return out
