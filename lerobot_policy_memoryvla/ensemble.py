"""CogACT's adaptive action ensemble, for policies queried at every control step.

The chunk predicted ``j`` calls ago proposes its ``j``-th action for the current step; the proposals of
the last K chunks are averaged with weights softmax(alpha * cos(proposal, newest proposal)).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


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
