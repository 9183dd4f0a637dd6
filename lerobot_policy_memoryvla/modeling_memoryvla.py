"""MemoryVLA as a LeRobot policy: the network (cognition -> PCMB -> action expert) and the policy glue
(``select_action``, ``predict_action_chunk``, ``forward``, ``reset``).

The Perceptual-Cognitive Memory Bank is recurrent policy state (``RolloutState``): one bank row per env,
one memory step per model call, cleared by ``reset()``. Training rebuilds the bank per sample from a
history window loaded through the delta indices (``training_window``), scanning it with the same memory
step that inference uses. Checkpoint files are read and checked in ``checkpoints``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os

import torch
from einops import repeat
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc import RTCConfig, RTCProcessor
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor, nn

from .action_expert import ActionExpert
from .checkpoints import check_checkpoint, load_starting_points
from .cognition import CNNBackbone, DinoSigLIPBackbone, VisionLanguageCognition, build_featurizer, build_llm
from .configuration_memoryvla import MemoryVLAConfig
from .distributed import (
    fp32_fsdp_reductions_and_buffers,
    lazy_parameters,
    loads_weights_elsewhere,
    materialise_lazily,
)
from .hub import model_card, read_eval_info
from .memory import MemoryState, PerceptualCognitiveMemory
from .rollout import RolloutState
from .training_window import TrainingWindows, chunk_index_table, episode_table, training_windows
from .validation import check_camera_image


class MemoryVLA(nn.Module):
    """The network: cognition -> PCMB -> action expert."""

    def __init__(self, config: MemoryVLAConfig, load_pretrained_weights: bool = False):
        super().__init__()
        # Backbone and LLM weights from timm / the hub, unless a converted VLM replaces them afterwards.
        load = load_pretrained_weights and config.pretrained_vlm is None
        if config.cnn_backbone is not None:
            vision = CNNBackbone(
                config.cnn_backbone,
                config.cnn_stride,
                config.image_size,
                config.cnn_weights if load else None,
            )
        else:
            vision = DinoSigLIPBackbone(
                build_featurizer(
                    config.dino_backbone, config.dino_kwargs, config.dino_weights if load else None
                ),
                build_featurizer(
                    config.siglip_backbone, config.siglip_kwargs, config.siglip_weights if load else None
                ),
            )
        llm = build_llm(config.llm_config, config.llm_name_or_path if load else None)
        if config.gradient_checkpointing:
            llm.gradient_checkpointing_enable()
        if config.vision_gradient_checkpointing:
            for featurizer in vision.featurizers.values():
                featurizer.set_grad_checkpointing(True)
        self.cognition = VisionLanguageCognition(
            vision, llm, config.perceptual_dim, config.perceptual_squeeze_dim
        )
        self.memory = PerceptualCognitiveMemory.from_config(config, self.cognition.num_perceptual_tokens)
        self.action_expert = ActionExpert.from_config(config)
        vision.requires_grad_(not config.freeze_vision_backbones)
        llm.requires_grad_(not config.freeze_llm)

    def encode(self, images: Tensor, valid: Tensor, tokens: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Working-memory tokens of B x F frames ``images`` [B, F, 3, H, W] with the prompt ``tokens`` and
        ``mask`` [B, S] of each sample: p [B, F, N_p, d_p], c [B, F, 1, d_c]. Only real frames (``valid``
        [B, F]) go through the VLM; padded slots (before the episode start) are neither written to the bank
        nor supervised, so their tokens are never read: they stay zero."""
        B, F = valid.shape
        real = valid.flatten().nonzero().squeeze(1)  # [R] indices into B*F
        p = images.new_zeros(B * F, self.cognition.num_perceptual_tokens, self.cognition.perceptual_dim)
        c = images.new_zeros(B * F, 1, self.cognition.cognitive_dim)
        if real.numel():
            tokens = repeat(tokens, "b s -> (b f) s", f=F).index_select(0, real)  # [R, S]
            mask = repeat(mask, "b s -> (b f) s", f=F).index_select(0, real)  # [R, S]
            p_real, c_real = self.cognition(
                images.flatten(0, 1).index_select(0, real), tokens, mask
            )  # [R, N_p, d_p], [R, 1, d_c]
            p = p.to(p_real.dtype).index_copy(0, real, p_real)
            c = c.to(c_real.dtype).index_copy(0, real, c_real)
        return p.unflatten(0, (B, F)), c.unflatten(0, (B, F))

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
        each frame reads the (detached) entries of the frames before it, exactly as W successive inference
        calls would (the memory's ``forward``: the inference memory step over the frames, or all frames at
        once when the bank starts empty and cannot consolidate within the window).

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


# LoRA's default targets (a regex over module names, as PEFT takes it): the LLM's and the ViTs' attention.
PEFT_TARGET_MODULES = (
    r"model\.cognition\.(llm\.layers\.\d+\.self_attn\.[qkvo]_proj"
    r"|vision_backbone\.(dino|siglip)_featurizer\.blocks\.\d+\.attn\.(qkv|proj))"
)
# The modules trained in full under LoRA: new relative to the pretrained VLM.
PEFT_FULLY_TRAINED = (
    "model.cognition.perceptual_compression",
    "model.cognition.projector",
    "model.memory",
    "model.action_expert",
)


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
            load_starting_points(self)
        if config.compile_model:  # in place: parameter names and checkpoints stay the same
            for module in (self.model.action_expert.net, *self.model.memory.streams()):
                module.compile(dynamic=True)
        self.register_buffer("_chunk_index", torch.tensor(chunk_index_table(config)), persistent=False)
        self._rollout: RolloutState | None = None
        # Full resets so far: a model call that a reset overtook (lerobot-rollout's RTC thread infers while
        # the strategy resets the engine for the next episode) does not write its episode's state back.
        self._episodes_started = 0
        # The camera frames of the last inference call, and of the last call before the last full reset:
        # LeRobot's RTC engine may start the next episode's first call on the finished episode's frame.
        self._last_frames: Tensor | None = None
        self._finished_frames: Tensor | None = None

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: MemoryVLAConfig | None = None, **kwargs):
        """Load a checkpoint (local folder or hub id), checked before the network is built (see
        ``checkpoints.check_checkpoint``)."""
        # All weights are in the checkpoint: do not fetch the backbones again, and load strictly.
        kwargs.setdefault("load_pretrained_weights", False)
        kwargs.setdefault("strict", True)
        # lerobot-train hands the dataset's statistics over and replaces the saved ones with them.
        config = check_checkpoint(
            pretrained_name_or_path, config, kwargs, require_action_stats=kwargs.get("dataset_stats") is None
        )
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

    def set_episodes(self, episode_index, first_index, length) -> None:
        """The training dataset's episodes (as in its metadata: episode index, global index of the first
        frame, number of frames), for the frame indices and the loss weights of ``loss_weighting``;
        ``make_policy`` passes them through ``dataset_meta``. Custom training loops call this themselves."""
        self._episodes = episode_table(episode_index, first_index, length).to(next(self.parameters()).device)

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

    # LoRA through lerobot-train --peft.* ------------------------------------------------------------------

    def _get_default_peft_targets(self) -> dict:
        """What ``--peft.method_type=LORA`` adapts when ``--peft.target_modules`` is not given: the attention
        projections of the pretrained VLM, the LLM's q/k/v/o and both ViTs' qkv/proj (its MLPs and
        embeddings stay frozen). The parts MemoryVLA adds to the pretrained VLM, or that a converted
        starting point holds at a fresh init (the SE bottleneck, the projector, the PCMB, the DiT), are
        trained in full (PEFT's ``modules_to_save``; ``--peft.full_training_modules`` replaces the list)."""
        return {"target_modules": PEFT_TARGET_MODULES, "modules_to_save": list(PEFT_FULLY_TRAINED)}

    # Recurrent state ----------------------------------------------------------------------------------

    @property
    def rollout(self) -> RolloutState | None:
        """The running episodes' state (memory bank, call counters, action queue), None after ``reset()``."""
        return self._rollout

    def reset(self, env_ids: list[int] | Tensor | None = None) -> None:
        """Start new episodes: clear memory bank, action queue and timestep counter.

        ``env_ids``: rows to reset (the others keep their episodes going); None resets every row and
        forgets the batch size (and a model call still running in another thread, such as lerobot-rollout's
        real-time-chunking thread, keeps its result out of the new episodes).
        """
        if env_ids is None or self._rollout is None:
            self._episodes_started += 1  # before the state is cleared: see predict_action_chunk
            self._finished_frames, self._last_frames = self._last_frames, None
            self._rollout = None
            return
        rows = torch.zeros(self._rollout.batch_size, dtype=torch.bool, device=self._rollout.calls.device)
        rows[torch.as_tensor(env_ids, dtype=torch.long, device=rows.device)] = True
        self._rollout = self._rollout.reset_rows(rows)

    def drop_queued_actions(self) -> None:
        """Forget the queued actions (the next step queries the model) but keep the memory."""
        if self._rollout is not None:
            self._rollout = self._rollout.without_queue()

    def episode_state(self, rows: list[int] | Tensor | None = None) -> dict[str, Tensor]:
        """Tensors to resume the running episodes elsewhere: the banks, the call counters and the last
        calls' memory timesteps, of every row or of the rows ``rows`` (in that order).

        Queued actions are not included: a restored policy starts with a model call.
        """
        if self._rollout is None:
            return {}
        index = (
            None
            if rows is None
            else torch.as_tensor(rows, dtype=torch.long, device=self._rollout.calls.device)
        )
        state = self._rollout.rows(index)
        return {**state.memory.state_dict(), "calls": state.calls, "timestep": state.timestep}

    def load_episode_state(self, state: dict[str, Tensor]) -> None:
        device = next(self.parameters()).device
        self.reset()
        if not state:
            return
        if missing := [key for key in ("calls", "timestep") if key not in state]:
            raise KeyError(f"Episode state needs {missing}; got keys {sorted(state)}.")
        state = {k: v.to(device).clone() for k, v in state.items()}
        calls, timestep = state.pop("calls"), state.pop("timestep")
        self._rollout = self._start(MemoryState.from_state_dict(state), calls, timestep)

    def _start(self, memory: MemoryState, calls: Tensor, timestep: Tensor) -> RolloutState:
        config = self.config
        ensemble = (config.ensemble_horizon, config.chunk_size) if config.action_ensemble else None
        sizes = (config.chunk_size, config.n_action_steps, config.action_dim, config.tokenizer_max_length)
        return RolloutState.start(memory, calls, timestep, sizes, ensemble)

    def _rollout_for(self, batch_size: int, device) -> RolloutState:
        """The running state, started with empty banks for ``batch_size`` envs after a reset."""
        if self._rollout is None:
            calls = torch.zeros(batch_size, dtype=torch.long, device=device)
            memory = self.model.memory.empty_state(batch_size, device=device)
            self._rollout = self._start(memory, calls, calls.float())
        elif self._rollout.batch_size != batch_size:
            raise ValueError(
                f"Batch size changed from {self._rollout.batch_size} to {batch_size} without reset(): the "
                "memory bank holds one row per env. Call policy.reset() before starting a new batch of episodes."
            )
        return self._rollout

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

    def _prompt(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The tokenized prompt [B, S] and its attention mask, which the preprocessor adds."""
        for key in (OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK):
            if key not in batch:
                raise KeyError(
                    f"Batch has no {key!r}: run the MemoryVLA preprocessor (prompt tokenizer) first."
                )
        return batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]

    def _inference_autocast(self, device: torch.device):
        """The config's autocast dtype on a GPU (bf16 for the paper and small presets), as in training;
        nothing on the CPU, where bf16 matmuls are slower."""
        if device.type != "cuda" or self.config.dtype == "float32":
            return contextlib.nullcontext()
        return torch.autocast("cuda", dtype=getattr(torch, self.config.dtype))

    def _start_new_episodes(self, tokens: Tensor, calling: Tensor | None = None) -> None:
        """Rows that start new episodes now, their bank, queue and clock cleared (the others go on): those
        whose instruction changed since their last call (``reset_on_task_change``: at once, their queued
        actions dropped), and those of ``calling`` ([B] bool, the rows whose model call is due; None:
        all) whose memory is ``reset_every_calls`` calls old."""
        rollout, config = self._rollout, self.config
        restart = torch.zeros_like(rollout.calls, dtype=torch.bool)  # [B]
        if config.reset_on_task_change and tokens.shape == rollout.prompt.shape:
            known = (rollout.prompt >= 0).all(dim=1)  # -1: no call since the reset, or a restored episode
            restart |= known & (tokens != rollout.prompt).any(dim=1)
        if config.reset_every_calls is not None:
            due = rollout.calls >= config.reset_every_calls
            restart |= due if calling is None else due & calling
        if restart.any():
            self._rollout = rollout.reset_rows(restart)

    @torch.no_grad()
    def _model_call(
        self,
        batch: dict[str, Tensor],
        rows: Tensor | None = None,
        noise: Tensor | None = None,
        executed: Tensor | None = None,
        prefix: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """One model call for all rows, or for the rows ``rows`` only: a memory step and a sampled chunk
        [B or len(rows), T, A]. ``executed`` [B']: the actions each row executed since its previous call
        (None: ``call_stride``, as ``select_action`` calls); the call's memory timestep is the last one's
        plus executed / memory_stride (0 at a row's first call), the unit of training's frame / stride.
        ``prefix``: (actions [B', T, A], weights [T]) for the sampler's prefix guidance. The camera has
        been checked by the caller."""
        images = batch[self.config.camera_key]
        rollout = self._rollout_for(images.shape[0], images.device)
        tokens, mask = self._prompt(batch)
        if rows is not None:
            images, tokens, mask = (x.index_select(0, rows) for x in (images, tokens, mask))
        state = rollout.rows(rows)
        if executed is None:
            executed = torch.full_like(state.timestep, float(self.config.call_stride))
        timestep = torch.where(state.calls > 0, state.timestep + executed / self.config.memory_stride, 0.0)
        with self._inference_autocast(images.device):
            p, c = self.model.cognition(images, tokens, mask)  # [B, N_p, d_p], [B, 1, d_c]
            p, c, memory = self.model.memory(state.memory, p[:, None], c[:, None], timestep[:, None])
            chunk = self.model.action_expert.sample(
                p[:, 0],
                c[:, 0],
                num_inference_steps=self.config.num_inference_steps,
                cfg_scale=self.config.cfg_scale,
                noise=noise,
                prefix=None if prefix is None else prefix[0],
                prefix_weights=None if prefix is None else prefix[1],
            )  # [B or len(rows), T, A], fp32; the bank stays fp32
        self._rollout = rollout.called(rows, memory, timestep, chunk, tokens)
        return chunk

    def supports_rtc(self) -> bool:
        """Real-time chunking (lerobot-rollout ``--inference.type=rtc``): ``predict_action_chunk`` takes the
        inference delay and the previous chunk's unexecuted actions."""
        return True

    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        **kwargs,
    ) -> Tensor:
        """[B, chunk_size, A] normalised actions for the current observation; one memory step.

        Real-time chunking (lerobot-rollout's RTC engine calls this whenever its queue runs low):
        ``prev_chunk_left_over`` [H, A] or [B, H, A] is the previous chunk's unexecuted rest (normalised,
        padded or cut to ``rtc_config.execution_horizon`` rows) and ``inference_delay`` the steps that will
        execute while this call runs. The new chunk is sampled with prefix guidance
        (``ActionExpert.sample``) towards the left-over, frozen over the delay and fading over the
        execution horizon as ``rtc_config.prefix_attention_schedule`` says. The memory stays one step per
        call, at the timestep training's unit gives it: the left-over's first action is the previous
        chunk's j-th, so j actions were executed since that call began, and the timestep advances by
        j / memory_stride (``RolloutState.executed_since_last_call``). Calls that come faster than the
        stride write entries closer together in time than training did (the bank then spans fewer frames
        before it consolidates); slower ones, further apart; the timesteps stay in the trained unit
        either way. Without ``prev_chunk_left_over`` each call counts as ``call_stride`` actions.

        The engine keeps its last observation across its reset, so an episode's first call may see the
        finished episode's last frame: a first call on exactly that frame returns its chunk but writes
        nothing, and the episode's memory starts at its first fresh frame.
        """
        episodes_started = self._episodes_started  # first: see the end
        images = self._camera(batch, ndim=4)
        fresh = self._rollout_for(images.shape[0], images.device)
        self._start_new_episodes(self._prompt(batch)[0])
        finished = self._finished_frames
        stale = (
            finished is not None
            and finished.shape == images.shape
            and bool((self._rollout.calls == 0).all())
            and torch.equal(finished, images)
        )
        self._last_frames = images
        if prev_chunk_left_over is None:
            chunk = self._model_call(batch, noise=kwargs.get("noise"))
        else:
            chunk = self._real_time_call(
                batch, inference_delay or 0, prev_chunk_left_over, kwargs.get("noise")
            )
        # lerobot-rollout's RTC thread calls this while the strategy may reset the policy for the next
        # episode: a call that a reset overtook leaves the new episodes an empty state, not its own (checked
        # after writing it, so that no order of the two threads lets it through)
        if self._episodes_started != episodes_started:
            self._rollout = None
        elif stale:
            self._rollout = fresh
        return chunk

    def _real_time_call(
        self, batch, delay: int, prev_chunk_left_over: Tensor, noise: Tensor | None
    ) -> Tensor:
        """The model call of a real-time-chunking step (see ``predict_action_chunk``)."""
        images = batch[self.config.camera_key]
        left_over = prev_chunk_left_over.to(images.device, torch.float32)
        left_over = left_over.expand(images.shape[0], *left_over.shape) if left_over.ndim == 2 else left_over
        if left_over.shape[0] != images.shape[0] or left_over.shape[2] != self.config.action_dim:
            raise ValueError(
                f"prev_chunk_left_over has shape {tuple(prev_chunk_left_over.shape)}; expected [H, "
                f"{self.config.action_dim}] or [{images.shape[0]}, H, {self.config.action_dim}]."
            )
        executed = self._rollout.executed_since_last_call(left_over)  # [B]
        prefix = self._rtc_prefix(left_over, delay, self.config.chunk_size - executed)
        return self._model_call(batch, noise=noise, executed=executed, prefix=prefix)

    def _rtc_prefix(self, left_over: Tensor, delay: int, rest: Tensor) -> tuple[Tensor, Tensor]:
        """The prefix guidance of a real-time-chunking call: the left-over [B, H, A] padded or cut to the
        chunk [B, T, A], and LeRobot's RTC prefix weights [B, T] (ones over the delay, then the schedule's
        fall to zero at the execution horizon), zero past each row's ``rest`` [B], the actions its last
        chunk really had left: LeRobot pads a shorter rest with zeros, which are not actions to follow
        (with a delay measured long, a frozen prefix over the padding would stop the arm mid-chunk)."""
        rtc = self.config.rtc_config or RTCConfig()
        T = self.config.chunk_size
        rows = min(left_over.shape[1], T)
        prefix = left_over.new_zeros(left_over.shape[0], T, left_over.shape[2])
        prefix[:, :rows] = left_over[:, :rows]
        horizon = min(rtc.execution_horizon, rows)
        weights = RTCProcessor(rtc).get_prefix_weights(delay, horizon, T).to(left_over.device)  # [T]
        real = torch.arange(T, device=left_over.device)[None] < rest.clamp(max=rows)[:, None]  # [B, T]
        return prefix, weights[None] * real

    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """[B, A]: the next queued action; the model is called whenever a row's queue runs empty."""
        images = self._camera(batch, ndim=4)
        rollout = self._rollout_for(images.shape[0], images.device)
        self._last_frames = images
        n = self.config.n_action_steps
        calling = None if self.config.action_ensemble else rollout.queue_pos >= n  # [B] whose call is due
        self._start_new_episodes(self._prompt(batch)[0], calling)
        if self.config.action_ensemble:
            chunk = self._model_call(batch, noise=kwargs.get("noise"))
            action, ensemble = self._rollout.ensemble.step(chunk, self.config.ensemble_alpha)
            self._rollout = dataclasses.replace(self._rollout, ensemble=ensemble)
            return action
        empty = self._rollout.queue_pos >= n  # [B]
        if empty.any():
            rows = None if empty.all() else empty.nonzero().squeeze(1)
            chunk = self._model_call(batch, rows, noise=kwargs.get("noise"))[:, :n]  # [B', n, A]
            self._rollout = self._rollout.queued(rows, chunk)
        action, self._rollout = self._rollout.next_action()  # [B, A]
        return action

    # Training -----------------------------------------------------------------------------------------

    def training_windows(self, batch: dict[str, Tensor]) -> TrainingWindows:
        """The history windows of a training batch (see ``training_window``), augmented in training mode."""
        windows = training_windows(
            self.config,
            batch,
            self._camera(batch, ndim=None),
            self._episodes,
            self._chunk_index,
            augment=self.training and self.config.augment_images,
        )
        if not windows.episodes_known and self.config.memory_window > 1 and not self._warned_unweighted:
            logging.warning(
                "The policy does not know the dataset's episodes (built without dataset_meta, or the batch "
                "lacks 'index'/'episode_index'): each window's frames are averaged, which weights an "
                "episode's first frames up to memory_window times more than its last. Call "
                "policy.set_episodes(...)."
            )
            self._warned_unweighted = True
        return windows

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean", **noise) -> tuple[Tensor, dict]:
        """Diffusion loss over history windows (see ``MemoryVLA.window_loss``), after the burn-in frames
        (``memory_burn_in``) filled the bank, each supervised frame weighted as ``loss_weighting`` says.

        ``reduction="none"`` returns the per-sample loss [B] (LeRobot's sample weighting).
        """
        H = self.config.memory_burn_in
        windows = self.training_windows(batch)
        images, valid, t = windows.images, windows.valid, windows.timesteps  # [B, F, ...]
        tokens, mask = self._prompt(batch)
        state = None
        if H:  # no gradients, no loss: the burn-in only fills the bank
            with torch.no_grad():
                p_h, c_h = self.model.encode(images[:, :H], valid[:, :H], tokens, mask)
                state = self.model.memory.empty_state(valid.shape[0], device=p_h.device)
                *_, state = self.model.memory(state, p_h, c_h, t[:, :H], valid[:, :H], frames=[])
        p, c = self.model.encode(images[:, H:], valid[:, H:], tokens, mask)  # [B, W, ...]
        losses = self.model.window_loss(
            p,
            c,
            t[:, H:],
            valid[:, H:],
            windows.chunks,
            windows.chunk_pad,
            self.config.supervised_positions,
            state=state,
            **noise,
        )  # [B, S]
        per_sample = (losses * windows.weights).sum(1)  # [B]
        info = {"memory_frames": valid.float().sum(1).mean().item(), "vlm_frames": int(valid.sum())}
        if reduction == "none":
            return per_sample, info
        return per_sample.mean(), info

    def get_optim_params(self) -> list[dict]:
        """Parameter groups: vision backbones and LLM get their own learning rate when configured."""
        cognition = self.model.cognition
        groups = [
            (list(cognition.vision_backbone.parameters()), self.config.optimizer_lr_vision),
            (list(cognition.llm.parameters()), self.config.optimizer_lr_llm),
        ]
        grouped = {id(p) for params, _ in groups for p in params}
        groups.append(([p for p in self.parameters() if id(p) not in grouped], None))
        out = []
        for params, lr in groups:
            params = [p for p in params if p.requires_grad]
            if params:
                out.append({"params": params} if lr is None else {"params": params, "lr": lr})
        return out
