"""Memory-conditioned diffusion action expert, section 3.4 of the paper.

A DiT denoises a chunk of T actions. The fused cognitive token c~ (projected and added to the diffusion
timestep embedding) is prepended to the action tokens as one condition token ("cognition attention"
through the joint self-attention); every block also cross-attends to the projected fused perceptual
tokens p~ ("perception attention"). Noise schedules and DDIM sampling come from diffusers.

The perception attention's keys and values depend on p~ only, not on the noisy chunk or the diffusion
step: the sampler computes them once per model call (``DiffusionTransformer.perception_keys_values``) and
shares them across its 10 DDIM steps and both classifier-free-guidance branches (at the paper's sizes they
were two thirds of the DiT's FLOPs when each of the 20 passes recomputed them). In training each block
computes them inside its own forward (where FSDP has gathered its weights), once per sample for its
repeated diffusion draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import get_timestep_embedding
from einops import rearrange, repeat
from timm.layers import Attention, Mlp
from torch import Tensor, nn

from .configuration_memoryvla import ConfigSpec


def _tanh_gelu() -> nn.Module:
    return nn.GELU(approximate="tanh")


class TimestepEmbedder(nn.Module):
    """Diffusion step -> 256-frequency sinusoid ([cos, sin]) -> Linear -> SiLU -> Linear."""

    def __init__(self, hidden_size: int, frequency_dim: int = 256):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(
            nn.Linear(frequency_dim, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size)
        )

    def forward(self, t: Tensor) -> Tensor:
        freqs = get_timestep_embedding(t, self.frequency_dim, flip_sin_to_cos=True, downscale_freq_shift=0)
        return self.mlp(freqs.to(self.mlp[0].weight.dtype))  # [B, hidden]


class CognitionEmbedder(nn.Module):
    """Projects the cognitive token; holds the learned unconditional token of classifier-free guidance."""

    def __init__(self, cognitive_dim: int, hidden_size: int):
        super().__init__()
        self.uncondition = nn.Parameter(torch.randn(1, cognitive_dim) * cognitive_dim**-0.5)
        self.linear = nn.Linear(cognitive_dim, hidden_size)

    def forward(self, c: Tensor, drop: Tensor | None = None) -> Tensor:
        # c: [B, d_c]; drop: [B] bool, rows conditioned on the unconditional token instead
        if drop is not None:
            c = torch.where(drop[:, None], self.uncondition.to(c.dtype), c)
        return self.linear(c)  # [B, hidden]


# Per block, the perception attention's keys and values [B, heads, N_p, head_dim]; None without it.
PerceptionKV = list[tuple[Tensor, Tensor]] | None


class DiTBlock(nn.Module):
    """x += SelfAttn(LN1 x); x += CrossAttn(LN3 x, P, P); x += MLP(LN2 x).

    The cross-attention's weights live in an ``nn.MultiheadAttention`` (its parameter names are the
    checkpoints'), applied here in two halves: the keys and values of P (``perception_keys_values``), and
    the queries and the output (``_perceive``); the same math, scale 1/sqrt(head_dim), no dropout.
    ``forward`` takes either P itself (the keys computed there, in the block's forward, as FSDP needs) or
    its keys and values computed once before (the sampler's, outside FSDP).
    """

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float, perception_attention: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(hidden_size, num_heads=num_heads, qkv_bias=True)
        if perception_attention:
            self.norm_perception = nn.LayerNorm(hidden_size, eps=1e-6)  # affine, unlike norm1/norm2
            self.perception_attention = nn.MultiheadAttention(hidden_size, num_heads, batch_first=True)
        else:
            self.norm_perception = self.perception_attention = None
        self.norm2 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(hidden_size, int(hidden_size * mlp_ratio), act_layer=_tanh_gelu)

    def _heads(self, x: Tensor, part: int) -> Tensor:
        """Projection ``part`` (0 queries, 1 keys, 2 values) of x [B, n, hidden] -> [B, heads, n, head_dim]."""
        attention = self.perception_attention
        width = attention.embed_dim
        rows = slice(part * width, (part + 1) * width)
        projected = F.linear(
            x, attention.in_proj_weight[rows], attention.in_proj_bias[rows]
        )  # [B, n, hidden]
        return rearrange(projected, "b n (h d) -> b h n d", h=attention.num_heads)

    def perception_keys_values(self, perception: Tensor) -> tuple[Tensor, Tensor]:
        """perception [B, N_p, hidden] -> keys, values [B, heads, N_p, head_dim]."""
        return self._heads(perception, 1), self._heads(perception, 2)

    def _perceive(self, x: Tensor, keys: Tensor, values: Tensor) -> Tensor:
        """x [R*B, 1+T, hidden]: R stacked copies of the B rows of keys/values [B, heads, N_p, head_dim]
        (the guidance branches, the repeated diffusion draws; copy r of row b at r*B + b) read the same keys
        and values, broadcast rather than copied."""
        q = self._heads(self.norm_perception(x), 0)  # [R*B, heads, 1+T, head_dim]
        B = keys.shape[0]
        if q.shape[0] % B:
            raise ValueError(f"{q.shape[0]} action rows cannot share the keys of {B} perception rows")
        q = rearrange(q, "(r b) h n d -> r b h n d", b=B)
        R = q.shape[0]
        read = F.scaled_dot_product_attention(q, keys.expand(R, *keys.shape), values.expand(R, *values.shape))
        read = rearrange(read, "r b h n d -> (r b) n (h d)")  # [R*B, 1+T, hidden]
        return self.perception_attention.out_proj(read)

    def forward(
        self,
        x: Tensor,
        perception: Tensor | None = None,
        perception_kv: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        # x: [R*B, 1+T, hidden]; perception: [B, N_p, hidden] the projected perceptual tokens, or
        # perception_kv: their keys and values [B, heads, N_p, head_dim], for the R stacked copies of B rows
        x = x + self.attn(self.norm1(x))
        if self.perception_attention is not None:
            keys, values = perception_kv or self.perception_keys_values(perception)
            x = x + self._perceive(x, keys, values)
        return x + self.mlp(self.norm2(x))


class FinalLayer(nn.Module):
    def __init__(self, hidden_size: int, out_dim: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(hidden_size, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear(self.norm_final(x))


@dataclass(frozen=True)
class DiTSpec(ConfigSpec):
    """The DiT's sizes: the config fields (and properties) of these names, documented in ``MemoryVLAConfig``;
    ``DiTSpec.from_config(config)``."""

    action_dim: int
    chunk_size: int
    cognitive_dim: int
    perceptual_dim: int
    dit_hidden_size: int
    dit_depth: int
    dit_num_heads: int
    dit_mlp_ratio: float
    perception_attention: bool


@dataclass(frozen=True)
class DiffusionSpec(ConfigSpec):
    """Training noise and sampling schedule: the config fields of these names, documented (with their
    defaults) in ``MemoryVLAConfig``; ``DiffusionSpec.from_config(config)``."""

    num_train_timesteps: int
    beta_schedule: str
    repeated_diffusion_steps: int
    cfg_dropout: float
    timestep_spacing: str
    clip_sample: bool


class DiffusionTransformer(nn.Module):
    """Predicts the noise of a noisy action chunk given the fused cognitive and perceptual tokens."""

    def __init__(self, spec: DiTSpec):
        super().__init__()
        hidden_size = spec.dit_hidden_size
        self.x_embedder = nn.Linear(spec.action_dim, hidden_size)
        self.t_embedder = TimestepEmbedder(hidden_size)
        self.cognition_embedder = CognitionEmbedder(spec.cognitive_dim, hidden_size)
        self.perception_embedder = (
            nn.Linear(spec.perceptual_dim, hidden_size) if spec.perception_attention else None
        )
        self.positional_embedding = nn.Parameter(torch.zeros(1 + spec.chunk_size, hidden_size))
        self.blocks = nn.ModuleList(
            DiTBlock(hidden_size, spec.dit_num_heads, spec.dit_mlp_ratio, spec.perception_attention)
            for _ in range(spec.dit_depth)
        )
        self.final_layer = FinalLayer(hidden_size, spec.action_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        nn.init.normal_(self.positional_embedding, std=0.02)
        for layer in (self.t_embedder.mlp[0], self.t_embedder.mlp[2]):
            nn.init.normal_(layer.weight, std=0.02)
        for block in self.blocks:
            if block.perception_attention is not None:  # perception attention starts as a no-op
                nn.init.zeros_(block.perception_attention.out_proj.weight)
                nn.init.zeros_(block.perception_attention.out_proj.bias)
        nn.init.zeros_(self.final_layer.linear.weight)  # the first prediction is eps = 0
        nn.init.zeros_(self.final_layer.linear.bias)

    def perception_keys_values(self, perception: Tensor) -> PerceptionKV:
        """Every block's keys and values of the fused perceptual tokens [B, N_p, d_p]: computed once, for
        all the passes that share these tokens (None without perception attention)."""
        if self.perception_embedder is None:
            return None
        projected = self.perception_embedder(perception)  # [B, N_p, hidden]
        return [block.perception_keys_values(projected) for block in self.blocks]

    def forward(
        self,
        noisy_actions: Tensor,
        t: Tensor,
        cognition: Tensor,
        perception: Tensor | None = None,
        drop: Tensor | None = None,
        *,
        perception_kv: PerceptionKV = None,
    ) -> Tensor:
        """eps [R*B, T, A] for noisy_actions [R*B, T, A] at diffusion steps t [R*B], conditioned on cognition
        [R*B, d_c] and on B rows of fused perceptual tokens, shared by the R stacked copies of them (copy r of
        row b at r*B + b; R = 1: one row each): ``perception`` [B, N_p, d_p] itself (each block computes its
        keys and values in its forward), or ``perception_kv``, ``perception_keys_values``' of them (computed
        once for every pass of a call). ``drop`` [R*B]: rows conditioned on the unconditional token."""
        condition = self.t_embedder(t) + self.cognition_embedder(cognition, drop)  # [R*B, hidden]
        x = torch.cat([condition[:, None], self.x_embedder(noisy_actions)], dim=1)  # [R*B, 1+T, hidden]
        x = x + self.positional_embedding  # [R*B, 1+T, hidden]
        projected = None
        if perception_kv is None and self.perception_embedder is not None:
            projected = self.perception_embedder(perception)  # [B, N_p, hidden]
        for i, block in enumerate(self.blocks):
            x = block(x, projected, None if perception_kv is None else perception_kv[i])
        return self.final_layer(x[:, 1:])  # [R*B, T, A]


class ActionExpert(nn.Module):
    """Diffusion training loss and DDIM sampling (with classifier-free guidance) around the DiT."""

    def __init__(self, dit: DiTSpec, diffusion: DiffusionSpec):
        super().__init__()
        self.net = DiffusionTransformer(dit)
        self.action_dim, self.chunk_size = dit.action_dim, dit.chunk_size
        self.repeated_diffusion_steps = diffusion.repeated_diffusion_steps
        self.cfg_dropout = diffusion.cfg_dropout
        schedule = dict(
            num_train_timesteps=diffusion.num_train_timesteps, beta_schedule=diffusion.beta_schedule
        )
        self.noise_scheduler = DDPMScheduler(prediction_type="epsilon", clip_sample=False, **schedule)
        # "trailing" starts at the last training step (pure noise under this schedule), where 1/sqrt(alpha_bar)
        # is ~2000: unclipped, the first predicted clean chunk amplifies any error of eps; clipping it to
        # [-1, 1] (the range of normalised actions) keeps it bounded. "leading" (90, ..., 0) is the authors'.
        self.sampler = DDIMScheduler(
            prediction_type="epsilon",
            set_alpha_to_one=True,
            timestep_spacing=diffusion.timestep_spacing,
            clip_sample=diffusion.clip_sample,
            clip_sample_range=1.0,
            **schedule,
        )

    @classmethod
    def from_config(cls, config) -> ActionExpert:
        """The action expert a :class:`MemoryVLAConfig` describes."""
        return cls(DiTSpec.from_config(config), DiffusionSpec.from_config(config))

    @property
    def num_train_timesteps(self) -> int:
        return self.noise_scheduler.config.num_train_timesteps

    def loss(
        self,
        p: Tensor,
        c: Tensor,
        actions: Tensor,
        action_pad: Tensor | None = None,
        *,
        noise: Tensor | None = None,
        timesteps: Tensor | None = None,
        drop: Tensor | None = None,
    ) -> Tensor:
        """Per-sample epsilon-MSE, each sample noised ``repeated_diffusion_steps`` times.

        Args:
            p: [B, N_p, d_p] fused perceptual tokens.  c: [B, 1, d_c] fused cognitive token.
            actions: [B, T, A] normalised target chunk.  action_pad: [B, T] bool, chunk steps past the
                episode end (excluded from the loss).
            noise / timesteps / drop: optional draws of shape [R, B, T, A] / [R, B] / [R, B] (R repeats);
                sampled when omitted (drop: the classifier-free-guidance condition dropout).
        Returns:
            [B] loss per sample.
        """
        R, B = self.repeated_diffusion_steps, actions.shape[0]
        if noise is None:
            noise = torch.randn((R, *actions.shape), device=actions.device, dtype=actions.dtype)
        if timesteps is None:
            timesteps = torch.randint(0, self.num_train_timesteps, (R, B), device=actions.device)
        if drop is None:
            drop = torch.rand(R, B, device=actions.device) < (self.cfg_dropout if self.training else 0.0)
        target = repeat(actions, "b t a -> (r b) t a", r=R)  # [R*B, T, A]
        noise = noise.flatten(0, 1)  # [R*B, T, A]
        noisy = self.noise_scheduler.add_noise(target, noise, timesteps.flatten())  # [R*B, T, A]
        eps = self.net(
            noisy,
            timesteps.flatten(),
            repeat(c[:, 0], "b d -> (r b) d", r=R),
            p,  # B rows: the R draws share each sample's keys and values
            drop.flatten(),
        )  # [R*B, T, A]
        error = F.mse_loss(eps.float(), noise.float(), reduction="none").mean(-1)  # [R*B, T]
        if action_pad is None:
            valid = torch.ones_like(error)
        else:
            valid = repeat(~action_pad, "b t -> (r b) t", r=R).float()  # [R*B, T]
        per_sample = (error * valid).sum(-1) / valid.sum(-1).clamp(min=1)  # [R*B]
        return per_sample.view(R, B).mean(0)  # [B]

    @torch.no_grad()
    def sample(
        self,
        p: Tensor,
        c: Tensor,
        *,
        num_inference_steps: int = 10,
        cfg_scale: float = 1.5,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        prefix: Tensor | None = None,
        prefix_weights: Tensor | None = None,
    ) -> Tensor:
        """DDIM (eta 0) from Gaussian noise to a normalised chunk [B, T, A] (fp32).

        With ``cfg_scale != 1`` the conditional and unconditional branches run as one doubled batch and
        eps = eps_u + s * (eps_c - eps_u); the perceptual tokens condition both branches.

        Prefix guidance (real-time chunking): ``prefix`` [B, T, A] holds the actions the chunk should start
        with (the previous chunk's unexecuted rest) and ``prefix_weights`` [T] or [B, T] how much each step
        must follow it (1: frozen, 0: free). At every step the predicted clean chunk
        x0 = (x_t - sqrt(1 - a_t) eps) / sqrt(a_t) (a_t: the cumulative alpha of step t) is moved towards
        the prefix, x0' = x0 + w * (prefix - x0), and eps is recomputed to match it,
        eps' = (x_t - sqrt(a_t) x0') / sqrt(1 - a_t) = eps - sqrt(a_t / (1 - a_t)) * w * (prefix - x0),
        which DDIM's step then follows. That is ΠGDM's guidance towards the prefix with the DiT's Jacobian
        taken as the identity, at the weight that moves x0 by w (no gradient through the DiT, no guidance
        weight to clip). At the last step a_{t-1} = 1, so the returned chunk equals the prefix where w = 1
        and blends into the sampled rest where the weights fall.
        """
        B = p.shape[0]
        # The sampler's state stays fp32 under autocast: only the DiT runs in the autocast dtype.
        x = noise.float() if noise is not None else None
        if x is None:
            x = torch.randn(
                (B, self.chunk_size, self.action_dim),
                device=p.device,
                dtype=torch.float32,
                generator=generator,
            )
        guided = cfg_scale != 1.0
        cognition, drop = c[:, 0], None
        # the keys and values of p~, once for every step and both branches (they share p~)
        perception_kv = self.net.perception_keys_values(p)
        if guided:
            cognition = torch.cat([cognition, cognition])
            drop = torch.arange(2 * B, device=p.device) >= B  # second half: unconditional
        self.sampler.set_timesteps(num_inference_steps, device=p.device)
        alphas = self.sampler.alphas_cumprod.to(p.device)  # [num_train_timesteps]
        for t in self.sampler.timesteps:
            model_in = torch.cat([x, x]) if guided else x  # [B or 2B, T, A]
            eps = self.net(
                model_in, t.expand(model_in.shape[0]), cognition, drop=drop, perception_kv=perception_kv
            ).float()
            if guided:
                eps_c, eps_u = eps.chunk(2)
                eps = eps_u + cfg_scale * (eps_c - eps_u)
            if prefix is not None:
                a = alphas[t]
                x0 = (x - (1 - a).sqrt() * eps) / a.sqrt()  # [B, T, A]
                x0 = x0 + prefix_weights.reshape(-1, self.chunk_size, 1) * (prefix.float() - x0)
                eps = (x - a.sqrt() * x0) / (1 - a).sqrt()
            x = self.sampler.step(eps, t, x).prev_sample  # [B, T, A]
        return x
