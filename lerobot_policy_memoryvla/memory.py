"""Perceptual-Cognitive Memory Bank (PCMB), section 3.3 of the paper.

State is data, modules are stateless: :class:`MemoryBank` holds one stream's entries for B independent
rows (one per env) as fixed-size tensors plus a length per row; :class:`MemoryStream` maps
``(bank, current tokens, timestep) -> (fused tokens, new bank)``; :class:`PerceptualCognitiveMemory`
runs the two streams. One memory step (``PerceptualCognitiveMemory.step``) serves an inference call and
each frame of the training scan over a history window; ``forward`` runs it over the frames of a call.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import get_timestep_embedding
from einops import rearrange, repeat
from torch import Tensor, nn

from .configuration_memoryvla import ConfigSpec


@dataclass(frozen=True)
class MemoryBank:
    """One stream's bank: up to ``L`` entries of ``N`` tokens x ``D`` channels for each of ``B`` rows.

    Slots ``[0, lengths[b])`` of row ``b`` hold its entries in temporal order; the other slots are empty
    and masked out of retrieval (their content is irrelevant).
    """

    entries: Tensor  # [B, L, N, D]
    timesteps: Tensor  # [B, L] float, the episode timestep of each entry
    lengths: Tensor  # [B] int64, number of filled slots

    @classmethod
    def empty(
        cls, batch_size: int, memory_length: int, num_tokens: int, dim: int, *, device=None, dtype=None
    ):
        return cls(
            entries=torch.zeros(batch_size, memory_length, num_tokens, dim, device=device, dtype=dtype),
            timesteps=torch.zeros(batch_size, memory_length, device=device),
            lengths=torch.zeros(batch_size, dtype=torch.long, device=device),
        )

    @property
    def batch_size(self) -> int:
        return self.entries.shape[0]

    @property
    def memory_length(self) -> int:
        return self.entries.shape[1]

    @property
    def valid(self) -> Tensor:
        """[B, L] bool: which slots hold an entry."""
        slots = torch.arange(self.memory_length, device=self.lengths.device)
        return slots[None, :] < self.lengths[:, None]

    def map(self, fn) -> MemoryBank:
        """Apply ``fn`` to every tensor (detach, ``to(device)``, row indexing, ...)."""
        return MemoryBank(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def reset_rows(self, rows: Tensor) -> MemoryBank:
        """Empty the rows where the [B] bool mask ``rows`` is True."""
        return replace(self, lengths=torch.where(rows.to(self.lengths.device), 0, self.lengths))

    def put_rows(self, index: Tensor, sub: MemoryBank) -> MemoryBank:
        """Return a copy whose rows ``index`` are replaced by the rows of ``sub``."""
        return MemoryBank(
            **{f.name: getattr(self, f.name).index_copy(0, index, getattr(sub, f.name)) for f in fields(self)}
        )


@dataclass(frozen=True)
class MemoryState:
    """The PCMB of B env rows: one bank per stream that has memory (None for a stream without)."""

    perceptual: MemoryBank | None
    cognitive: MemoryBank | None

    def _banks(self):
        return {"perceptual": self.perceptual, "cognitive": self.cognitive}

    @property
    def batch_size(self) -> int:
        banks = [b for b in self._banks().values() if b is not None]
        return banks[0].batch_size if banks else 0

    def map(self, fn) -> MemoryState:
        return MemoryState(**{k: None if b is None else b.map(fn) for k, b in self._banks().items()})

    def detach(self) -> MemoryState:
        return self.map(Tensor.detach)

    def to(self, device) -> MemoryState:
        return self.map(lambda t: t.to(device))

    def clone(self) -> MemoryState:
        """A copy made of ordinary tensors (also turns inference-mode tensors into normal ones)."""
        return self.map(Tensor.clone)

    def select_rows(self, index: Tensor) -> MemoryState:
        return self.map(lambda t: t.index_select(0, index.to(t.device)))

    def put_rows(self, index: Tensor, sub: MemoryState) -> MemoryState:
        return MemoryState(
            **{
                k: None if b is None else b.put_rows(index.to(b.lengths.device), getattr(sub, k))
                for k, b in self._banks().items()
            }
        )

    def reset_rows(self, rows: Tensor) -> MemoryState:
        return MemoryState(**{k: None if b is None else b.reset_rows(rows) for k, b in self._banks().items()})

    def state_dict(self) -> dict[str, Tensor]:
        """Flat ``{"perceptual.entries": ..., ...}`` for torch.save / safetensors."""
        out = {}
        for name, bank in self._banks().items():
            if bank is not None:
                out.update({f"{name}.{f.name}": getattr(bank, f.name) for f in fields(bank)})
        return out

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> MemoryState:
        def bank(name):
            keys = [f.name for f in fields(MemoryBank)]
            present = [f"{name}.{k}" in state for k in keys]
            if not any(present):
                return None
            if not all(present):
                missing = [f"{name}.{k}" for k, p in zip(keys, present, strict=True) if not p]
                raise KeyError(f"Memory state is missing {missing}.")
            return MemoryBank(**{k: state[f"{name}.{k}"] for k in keys})

        return cls(perceptual=bank("perceptual"), cognitive=bank("cognitive"))


class TimestepEncoder(nn.Module):
    """TE(t): sinusoid ([cos, sin], max period 10000) of D/4 frequencies, then Linear -> SiLU -> Linear."""

    def __init__(self, dim: int):
        super().__init__()
        self.frequency_dim = dim // 4
        self.mlp = nn.Sequential(nn.Linear(self.frequency_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: Tensor) -> Tensor:
        freqs = get_timestep_embedding(
            t.flatten(), self.frequency_dim, flip_sin_to_cos=True, downscale_freq_shift=0
        )
        freqs = freqs.to(self.mlp[0].weight.dtype)  # [B*L, D/4]
        return self.mlp(freqs).unflatten(0, t.shape)  # [B, L, D]


class RetrievalBlock(nn.Module):
    """One retrieval layer: cross-attention from the current tokens to the bank, then an FFN, both post-LN.

    With one head and no output projection this is exactly the authors' block (so their weights load).
    """

    def __init__(self, dim: int, num_heads: int = 1):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.attn_norm = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.ffn_norm = nn.LayerNorm(dim)

    def _heads(self, projection: nn.Linear, x: Tensor) -> Tensor:
        return rearrange(projection(x), "b n (h d) -> b h n d", h=self.num_heads)  # [B, H, N, D/H]

    def attend(self, x: Tensor, keys: Tensor, values: Tensor, mask: Tensor) -> Tensor:
        """[B, N, D] what the queries x read from the bank: the cross-attention's output, before the
        residual. keys/values: [B, M, D] the flattened bank; mask: [B, M] bool (True = attend)."""
        q, k, v = (
            self._heads(self.q_proj, x),
            self._heads(self.k_proj, keys),
            self._heads(self.v_proj, values),
        )
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])  # [B, H, N, D/H]
        return rearrange(attn, "b h n d -> b n (h d)")  # [B, N, D]

    def forward(self, x: Tensor, keys: Tensor, values: Tensor, mask: Tensor) -> Tensor:
        x = self.attn_norm(x + self.attend(x, keys, values, mask))  # [B, N, D]
        return self.ffn_norm(x + self.ffn(x))  # [B, N, D]

    def attention_weights(self, x: Tensor, keys: Tensor, mask: Tensor) -> Tensor:
        """[B, H, N, M] the attention of the queries x over the bank's M tokens that ``forward`` applies
        inside its fused kernel, computed again for inspection (``probe.MemoryProbe``); rows sum to 1."""
        q, k = self._heads(self.q_proj, x), self._heads(self.k_proj, keys)  # [B, H, N, d], [B, H, M, d]
        scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5  # [B, H, N, M]
        return scores.masked_fill(~mask[:, None, None, :], float("-inf")).softmax(dim=-1)


class GateFusion(nn.Module):
    """x~ = g * H + (1 - g) * x with g = sigmoid(W [x; H]); g starts near 0.5.

    The authors' code computes s = sigmoid(proj([x; H])) as the weight of x; since 1 - sigmoid(z) =
    sigmoid(-z), their ``proj`` converts to ours by negating its weight and bias.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.proj = nn.Linear(2 * dim, dim)
        nn.init.normal_(self.proj.weight, std=1e-3)
        nn.init.zeros_(self.proj.bias)

    def weight(self, x: Tensor, retrieved: Tensor) -> Tensor:
        """g [B, N, D], the share of the retrieved tokens in the fused ones."""
        return torch.sigmoid(self.proj(torch.cat([x, retrieved], dim=-1)))

    def forward(self, x: Tensor, retrieved: Tensor) -> Tensor:
        g = self.weight(x, retrieved)  # [B, N, D]
        return g * retrieved + (1 - g) * x


@dataclass(frozen=True)
class MemorySpec(ConfigSpec):
    """The settings of a memory stream: the config fields of these names (documented, with their defaults,
    in ``MemoryVLAConfig``); ``MemorySpec.from_config(config)``."""

    memory_length: int
    n_retrieval_layers: int
    memory_num_heads: int
    memory_timestep_encoding: bool
    memory_fusion: str
    memory_consolidation: str
    memory_write: str


class MemoryStream(nn.Module):
    """Retrieval, fusion and consolidation of one stream (perceptual or cognitive)."""

    def __init__(self, dim: int, num_tokens: int, spec: MemorySpec):
        super().__init__()
        self.dim, self.num_tokens, self.spec = dim, num_tokens, spec
        self.retrieval_blocks = nn.ModuleList(
            RetrievalBlock(dim, spec.memory_num_heads) for _ in range(spec.n_retrieval_layers)
        )
        self.gate = GateFusion(dim) if spec.memory_fusion == "gate" else None
        self.timestep_encoder = TimestepEncoder(dim) if spec.memory_timestep_encoding else None

    @property
    def memory_length(self) -> int:
        return self.spec.memory_length

    @property
    def write_fused(self) -> bool:
        return self.spec.memory_write == "fused"

    def empty_bank(self, batch_size: int, *, device=None, dtype=None) -> MemoryBank:
        return MemoryBank.empty(
            batch_size, self.memory_length, self.num_tokens, self.dim, device=device, dtype=dtype
        )

    def retrieve(self, bank: MemoryBank, x: Tensor) -> Tensor:
        """H: what the current tokens x [B, N, D] read from the bank, through the retrieval layers."""
        entries = bank.entries.to(x.dtype)  # [B, L, N, D]
        keys = entries
        if self.timestep_encoder is not None:
            keys = entries + self.timestep_encoder(bank.timesteps)[:, :, None, :].to(x.dtype)  # [B, L, N, D]
        keys = rearrange(keys, "b l n d -> b (l n) d")  # [B, L*N, D]
        values = rearrange(entries, "b l n d -> b (l n) d")  # [B, L*N, D]
        valid = bank.valid
        # An empty row attends to its (zero) empty slots instead of nothing, which keeps the softmax
        # finite; its result is discarded by `fuse`.
        valid = valid | ~valid.any(dim=1, keepdim=True)  # [B, L]
        mask = repeat(valid, "b l -> b (l n)", n=entries.shape[2])  # [B, L*N]
        h = x
        for block in self.retrieval_blocks:
            h = block(h, keys, values, mask)  # [B, N, D]
        return h

    def fuse(self, x: Tensor, retrieved: Tensor, has_history: Tensor) -> Tensor:
        fused = self.gate(x, retrieved) if self.gate is not None else (x + retrieved) / 2
        return torch.where(has_history[:, None, None], fused, x)  # empty history: exactly x

    def write(self, bank: MemoryBank, x: Tensor, t: Tensor, write_mask: Tensor) -> MemoryBank:
        """Append x [B, N, D] at timestep t [B] to the rows where write_mask [B] is True, then consolidate."""
        B, L = bank.batch_size, bank.memory_length
        x = x.detach().to(bank.entries.dtype)  # entries carry no gradient (the authors' training)
        entries = torch.cat([bank.entries, torch.zeros_like(bank.entries[:, :1])], dim=1)  # [B, L+1, N, D]
        times = torch.cat([bank.timesteps, torch.zeros_like(bank.timesteps[:, :1])], dim=1)  # [B, L+1]
        slots = torch.arange(L + 1, device=x.device)
        new_slot = (slots[None, :] == bank.lengths[:, None]) & write_mask[:, None]  # [B, L+1]
        entries = torch.where(new_slot[:, :, None, None], x[:, None], entries)
        times = torch.where(new_slot, t[:, None].to(times.dtype), times)
        lengths = bank.lengths + write_mask.long()  # [B]

        # Overflowing rows (L+1 entries) drop one slot: FIFO drops the oldest, merge replaces the most
        # similar adjacent pair (i, i+1) by its average at position i (keeping t_i, the earlier one).
        if self.spec.memory_consolidation == "fifo":
            drop = torch.zeros(B, dtype=torch.long, device=x.device)  # [B]
            keep = entries
        else:
            unit = F.normalize(entries.float(), dim=-1)  # [B, L+1, N, D]
            similarity = (unit[:, :-1] * unit[:, 1:]).sum(-1).mean(-1)  # [B, L] cos of pair (i, i+1)
            pair = similarity.argmax(dim=1)  # [B]
            first = entries.gather(1, pair[:, None, None, None].expand(-1, 1, *entries.shape[2:]))
            second = entries.gather(1, (pair + 1)[:, None, None, None].expand(-1, 1, *entries.shape[2:]))
            is_pair = (slots == pair[:, None])[:, :, None, None]  # [B, L+1, 1, 1]
            keep = torch.where(is_pair, (first + second) / 2, entries)
            drop = pair + 1  # [B]
        source = (
            slots[None, :L] + (slots[None, :L] >= drop[:, None]).long()
        )  # [B, L] slot read by each kept slot
        consolidated = keep.gather(1, source[:, :, None, None].expand(-1, -1, *entries.shape[2:]))
        consolidated_times = times.gather(1, source)
        overflow = lengths > L  # [B]
        return MemoryBank(
            entries=torch.where(overflow[:, None, None, None], consolidated, entries[:, :L]),
            timesteps=torch.where(overflow[:, None], consolidated_times, times[:, :L]),
            lengths=lengths.clamp(max=L),
        )

    def read(self, bank: MemoryBank, x: Tensor) -> Tensor:
        """Retrieve and fuse: the working-memory tokens x [B, N, D] after reading the bank."""
        return self.fuse(x, self.retrieve(bank, x), has_history=bank.lengths > 0)  # [B, N, D]

    def forward(
        self, bank: MemoryBank, x: Tensor, t: Tensor, write_mask: Tensor
    ) -> tuple[Tensor, MemoryBank]:
        """Read (before writing, so a frame never attends to itself), fuse, then write."""
        fused = self.read(bank, x)  # [B, N, D]
        new_bank = self.write(bank, fused if self.write_fused else x, t, write_mask)
        return fused, new_bank

    def window_banks(self, x: Tensor, t: Tensor, valid: Tensor, frames: list[int]) -> MemoryBank | None:
        """The banks that the frames ``frames`` of B windows read, all at once, when they are known without
        the scan: raw writes, at most L frames (nothing is consolidated) and padding only before the first
        real frame. Then frame k's bank holds exactly the raw tokens of the real frames before it, in order.

        x: [B, W, N, D] tokens, t: [B, W] timesteps, valid: [B, W]. Returns a bank of B*S rows (frame
        ``frames[s]`` of window b in row b*S + s), or None when the scan is needed.
        """
        B, W = valid.shape
        if self.write_fused or self.memory_length < W:
            return None
        # LeRobot pads only before the episode start; the meta device (FLOP counting) has no values to check.
        if valid.device.type != "meta" and not bool((valid[:, 1:] >= valid[:, :-1]).all()):
            return None
        S = len(frames)
        first = W - valid.long().sum(1)  # [B] index of the first real frame
        slots = torch.arange(W, device=x.device)
        source = (first[:, None] + slots[None]).clamp(max=W - 1)  # [B, W] frame held by each slot
        entries = x.detach().gather(1, source[:, :, None, None].expand(-1, -1, *x.shape[2:]))  # [B, W, N, D]
        times = t.gather(1, source)  # [B, W]
        reader = torch.tensor(frames, device=x.device)  # [S]
        lengths = (reader[None] - first[:, None]).clamp(min=0)  # [B, S] real frames before each reader
        return MemoryBank(
            entries=entries[:, None]
            .expand(-1, S, -1, -1, -1)
            .flatten(0, 1)
            .to(torch.float32),  # [B*S, W, N, D]
            timesteps=times[:, None].expand(-1, S, -1).flatten(0, 1).float(),  # [B*S, W]
            lengths=lengths.flatten(),  # [B*S]
        )


class PerceptualCognitiveMemory(nn.Module):
    """The two-stream PCMB; a stream without memory passes its tokens through unchanged."""

    def __init__(
        self,
        perceptual_dim: int,
        num_perceptual_tokens: int,
        cognitive_dim: int,
        memory_type: str,
        spec: MemorySpec,
    ):
        super().__init__()
        use_perceptual = memory_type in ("both", "perceptual")
        use_cognitive = memory_type in ("both", "cognitive")
        self.perceptual_stream = (
            MemoryStream(perceptual_dim, num_perceptual_tokens, spec) if use_perceptual else None
        )
        self.cognitive_stream = MemoryStream(cognitive_dim, 1, spec) if use_cognitive else None

    @classmethod
    def from_config(cls, config, num_perceptual_tokens: int) -> PerceptualCognitiveMemory:
        """The PCMB a :class:`MemoryVLAConfig` describes."""
        return cls(
            config.perceptual_dim,
            num_perceptual_tokens,
            config.cognitive_dim,
            config.memory_type,
            MemorySpec.from_config(config),
        )

    def streams(self) -> list[MemoryStream]:
        """The streams with memory (none for memory_type="none")."""
        return [s for s in (self.perceptual_stream, self.cognitive_stream) if s is not None]

    def empty_state(self, batch_size: int, *, device=None, dtype=None) -> MemoryState:
        def bank(stream):
            return None if stream is None else stream.empty_bank(batch_size, device=device, dtype=dtype)

        return MemoryState(perceptual=bank(self.perceptual_stream), cognitive=bank(self.cognitive_stream))

    def forward(
        self,
        state: MemoryState | None,
        p: Tensor,
        c: Tensor,
        t: Tensor,
        valid: Tensor | None = None,
        frames: list[int] | None = None,
    ) -> tuple[Tensor | None, Tensor | None, MemoryState | None]:
        """The memory over the F frames of B histories, in temporal order: an inference call is one frame,
        a training window W frames, a burn-in its frames without outputs. Every use of the memory's weights
        goes through here, because FSDP gathers a wrapped module's sharded parameters only inside its forward.

        Args:
            state: the banks before the first frame, or None for empty banks when the state after the last
                frame is not needed (a training window without burn-in). Then, when no bank can consolidate
                within the frames (see ``MemoryStream.window_banks``), the frames read all at once instead of
                scanning; the result is the same.
            p: [B, F, N_p, d_p] and c: [B, F, 1, d_c] working-memory tokens.  t: [B, F] their timesteps.
            valid: [B, F] bool, False for padding frames (never written); default all True.
            frames: the S frames whose fused tokens are returned; default all F.
        Returns:
            p~ [B, S, N_p, d_p] and c~ [B, S, 1, d_c] (None for no frames), and the state after the last
            frame (None when ``state`` was None).
        """
        B, F = p.shape[:2]
        valid = torch.ones(B, F, dtype=torch.bool, device=p.device) if valid is None else valid
        frames = list(range(F)) if frames is None else frames
        if state is not None:
            return self._scan(state, p, c, t, valid, frames)
        at_once = self._read_at_once(p, c, t, valid, frames)
        if at_once is not None:
            return *at_once, None
        fused_p, fused_c, _ = self._scan(self.empty_state(B, device=p.device), p, c, t, valid, frames)
        return fused_p, fused_c, None

    def _read_at_once(
        self, p: Tensor, c: Tensor, t: Tensor, valid: Tensor, frames: list[int]
    ) -> tuple[Tensor, Tensor] | None:
        """What the frames ``frames`` of B histories that start with empty banks read, in one batched step,
        when the banks are known without the scan (see ``MemoryStream.window_banks``); else None."""
        B, S = valid.shape[0], len(frames)
        out = []
        for stream, x in ((self.perceptual_stream, p), (self.cognitive_stream, c)):
            readers = x[:, frames]  # [B, S, N, D]
            if stream is None:
                out.append(readers)
                continue
            banks = stream.window_banks(x, t, valid, frames)
            if banks is None:
                return None
            out.append(stream.read(banks, readers.flatten(0, 1)).unflatten(0, (B, S)))
        return out[0], out[1]

    def _scan(
        self, state: MemoryState, p: Tensor, c: Tensor, t: Tensor, valid: Tensor, frames: list[int]
    ) -> tuple[Tensor | None, Tensor | None, MemoryState]:
        """The memory step, frame after frame from ``state`` (arguments as ``forward``)."""
        fused_p, fused_c = [], []
        for k in range(valid.shape[1]):
            if k not in frames and not valid[:, k].any():
                continue  # a step that writes no row and whose result is not needed changes nothing
            p_k, c_k, state = self.step(state, p[:, k], c[:, k], t[:, k], valid[:, k])
            if k in frames:
                fused_p.append(p_k)
                fused_c.append(c_k)
        if not frames:
            return None, None, state
        return torch.stack(fused_p, dim=1), torch.stack(fused_c, dim=1), state

    def step(
        self, state: MemoryState, p: Tensor, c: Tensor, t: Tensor, write_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor, MemoryState]:
        """One memory step: the same for an inference call and for each frame of a training scan.

        Args:
            state: banks of the B rows.
            p: [B, N_p, d_p] current perceptual tokens.  c: [B, 1, d_c] current cognitive token.
            t: [B] episode timestep of the current frame.
            write_mask: [B] bool, rows whose frame is written (False for padding frames); default all.
        Returns:
            p~ [B, N_p, d_p], c~ [B, 1, d_c] and the new state.
        """
        if write_mask is None:
            write_mask = torch.ones(p.shape[0], dtype=torch.bool, device=p.device)
        perceptual = cognitive = None
        if self.perceptual_stream is not None:
            p, perceptual = self.perceptual_stream(state.perceptual, p, t, write_mask)
        if self.cognitive_stream is not None:
            c, cognitive = self.cognitive_stream(state.cognitive, c, t, write_mask)
        return p, c, MemoryState(perceptual=perceptual, cognitive=cognitive)
