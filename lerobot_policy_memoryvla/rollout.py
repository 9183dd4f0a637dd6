"""What the policy carries from one control step of B running episodes to the next, as frozen data
(``RolloutState``): the memory bank, the model-call counter and the last call's memory timestep, the last
chunk and prompt (for real-time chunking and the deployment resets), the action queue and, when the
policy is queried every step, CogACT's adaptive action ensemble (``EnsembleState``).

The ensemble: the chunk predicted ``j`` calls ago proposes its ``j``-th action for the current step; the
proposals of the last K chunks are averaged with weights softmax(alpha * cos(proposal, newest proposal)).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from .memory import MemoryState


@dataclass(frozen=True)
class EnsembleState:
    history: Tensor  # [B, K, T, A] the last K chunks, newest last
    count: Tensor  # [B] int64, how many of them are real (since the row's reset)

    @classmethod
    def empty(
        cls, batch_size: int, horizon: int, chunk_size: int, action_dim: int, *, device=None, dtype=None
    ):
        return cls(
            history=torch.zeros(batch_size, horizon, chunk_size, action_dim, device=device, dtype=dtype),
            count=torch.zeros(batch_size, dtype=torch.long, device=device),
        )

    def reset_rows(self, rows: Tensor) -> EnsembleState:
        return EnsembleState(self.history, torch.where(rows.to(self.count.device), 0, self.count))

    def step(self, chunk: Tensor, alpha: float) -> tuple[Tensor, EnsembleState]:
        """Add the newest chunk [B, T, A]; return the ensembled action [B, A] and the new state."""
        K = self.history.shape[1]
        history = torch.cat(
            [self.history[:, 1:], chunk[:, None].to(self.history.dtype)], dim=1
        )  # [B, K, T, A]
        count = (self.count + 1).clamp(max=K)  # [B]
        age = torch.arange(K, device=chunk.device)  # age j: predicted j calls ago
        proposals = history[:, K - 1 - age, age]  # [B, K, A]
        similarity = F.cosine_similarity(proposals, proposals[:, :1], dim=-1)  # [B, K]
        logits = torch.where(age[None] < count[:, None], alpha * similarity, float("-inf"))
        weights = torch.softmax(logits, dim=1)  # [B, K]
        action = (weights[:, :, None] * proposals).sum(dim=1)  # [B, A]
        return action, EnsembleState(history, count)


@dataclass(frozen=True)
class RolloutState:
    """The recurrent state of B episodes, one row per env; every update returns a new state."""

    memory: MemoryState
    calls: Tensor  # [B] int64 model calls since each row's reset
    timestep: Tensor  # [B] float32 the memory timestep of each row's last call (frames since reset / stride)
    chunk: Tensor  # [B, T, A] each row's last chunk, normalised (what real-time chunking hands back)
    prompt: Tensor  # [B, S] int64 each row's last prompt tokens (a new instruction starts a new memory)
    queue: Tensor  # [B, n_action_steps, A] the first actions of each row's last chunk
    queue_pos: Tensor  # [B] int64 index of the next queued action; n_action_steps means empty
    ensemble: EnsembleState | None  # the last chunks, when the policy ensembles instead of queueing

    @classmethod
    def start(
        cls,
        memory: MemoryState,
        calls: Tensor,
        timestep: Tensor,
        sizes: tuple[int, int, int, int],
        ensemble: tuple[int, int] | None = None,
    ) -> RolloutState:
        """B episodes at the bank ``memory`` after ``calls`` [B] model calls, the last at ``timestep`` [B]
        (an empty bank and zeros for new episodes, or a restored state), with an empty queue; ``sizes``:
        (chunk_size, n_action_steps, action_dim, prompt length); ``ensemble``: (horizon, chunk_size) of the
        action ensemble, None without one."""
        B, device = calls.shape[0], calls.device
        chunk_size, n_action_steps, action_dim, prompt_length = sizes
        return cls(
            memory=memory,
            calls=calls,
            timestep=timestep.float(),
            chunk=torch.zeros(B, chunk_size, action_dim, device=device),
            prompt=torch.full((B, prompt_length), -1, dtype=torch.long, device=device),
            queue=torch.zeros(B, n_action_steps, action_dim, device=device),
            queue_pos=torch.full((B,), n_action_steps, dtype=torch.long, device=device),
            ensemble=None
            if ensemble is None
            else EnsembleState.empty(B, *ensemble, action_dim, device=device),
        )

    @property
    def batch_size(self) -> int:
        return self.calls.shape[0]

    def reset_rows(self, rows: Tensor) -> RolloutState:
        """Rows ``rows`` ([B] bool) start new episodes; the others go on."""
        return RolloutState(
            memory=self.memory.reset_rows(rows),
            calls=torch.where(rows, 0, self.calls),
            timestep=torch.where(rows, 0.0, self.timestep),
            chunk=self.chunk,
            prompt=torch.where(rows[:, None], -1, self.prompt),
            queue=self.queue,
            queue_pos=torch.where(rows, self.queue.shape[1], self.queue_pos),
            ensemble=None if self.ensemble is None else self.ensemble.reset_rows(rows),
        )

    def rows(self, index: Tensor | None) -> RolloutState:
        """The state of the rows ``index`` only (all rows for None), for one model call."""
        if index is None:
            return self

        def pick(x: Tensor) -> Tensor:
            return x.index_select(0, index)

        return replace(
            self,
            memory=self.memory.select_rows(index),
            calls=pick(self.calls),
            timestep=pick(self.timestep),
            chunk=pick(self.chunk),
            prompt=pick(self.prompt),
            queue=pick(self.queue),
            queue_pos=pick(self.queue_pos),
            ensemble=None,
        )

    def called(
        self, index: Tensor | None, memory: MemoryState, timestep: Tensor, chunk: Tensor, prompt: Tensor
    ) -> RolloutState:
        """After a model call of the rows ``index`` (all for None) at memory timesteps ``timestep`` [B'] that
        left their bank at ``memory``, produced ``chunk`` [B', T, A] from the prompt ``prompt`` [B', S]."""
        chunk = chunk.to(self.chunk.dtype)
        if index is None:
            return replace(
                self, memory=memory, calls=self.calls + 1, timestep=timestep, chunk=chunk, prompt=prompt
            )
        return replace(
            self,
            memory=self.memory.put_rows(index, memory),
            calls=self.calls.index_copy(0, index, self.calls.index_select(0, index) + 1),
            timestep=self.timestep.index_copy(0, index, timestep),
            chunk=self.chunk.index_copy(0, index, chunk),
            prompt=self.prompt.index_copy(0, index, prompt),
        )

    def executed_since_last_call(self, left_over: Tensor) -> Tensor:
        """[B] float: the actions each row executed since its last model call began, read from what
        real-time chunking hands back, the unexecuted rest of that call's chunk ``left_over`` [B, H, A]
        (cut or zero-padded to H rows). The rest starts at the chunk's j-th action: j were executed (the
        inference delay's included). j is the first index where the chunk's next rows equal the left-over's
        first rows (all of them up to the chunk's end or H), so a chunk that holds still at its end is not
        matched too early; a row whose left-over matches nowhere (its queue ran dry and was padded) executed
        the whole chunk, T."""
        B, T, _ = self.chunk.shape
        H = left_over.shape[1]
        if H == 0:  # an execution horizon of 0 hands back nothing to count by
            raise ValueError("prev_chunk_left_over has no rows: set --inference.rtc.execution_horizon >= 1.")
        executed = torch.full((B,), float(T), device=self.chunk.device)
        found = torch.zeros(B, dtype=torch.bool, device=self.chunk.device)
        for j in range(T):
            rows = min(H, T - j)
            same = torch.isclose(self.chunk[:, j : j + rows], left_over[:, :rows], atol=1e-6).all(-1).all(-1)
            new = same & ~found  # [B]
            executed = torch.where(new, float(j), executed)
            found |= same
        return executed

    def queued(self, index: Tensor | None, actions: Tensor) -> RolloutState:
        """The rows ``index`` (all for None) queue ``actions`` [B', n_action_steps, A] from their first."""
        actions = actions.to(self.queue.dtype)
        if index is None:
            return replace(self, queue=actions, queue_pos=torch.zeros_like(self.queue_pos))
        return replace(
            self,
            queue=self.queue.index_copy(0, index, actions),
            queue_pos=self.queue_pos.index_fill(0, index, 0),
        )

    def next_action(self) -> tuple[Tensor, RolloutState]:
        """[B, A] the next queued action of every row (none may be empty), and the state after it."""
        action = self.queue[torch.arange(self.batch_size, device=self.queue.device), self.queue_pos]
        return action, replace(self, queue_pos=self.queue_pos + 1)

    def without_queue(self) -> RolloutState:
        """The queued actions forgotten (every row's next step calls the model); the bank kept."""
        return replace(self, queue_pos=torch.full_like(self.queue_pos, self.queue.shape[1]))
