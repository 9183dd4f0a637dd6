"""What the Perceptual-Cognitive Memory Bank holds and what each model call reads from it.

    with MemoryProbe(policy) as probe:
        ...  # run the policy: select_action, lerobot-eval's rollout, ...
    call = probe.calls[-1]
    call.cognitive.entry_weights()  # [B, L]: how much the call's cognitive token read from each entry

The probe only attaches forward hooks (to the cognition module, the PCMB and its retrieval layers) and
removes them on exit: no module changes, and nothing runs while no probe is attached. It records inference
calls, i.e. memory forwards of one frame that start from a bank (``select_action``/``predict_action_chunk``);
training forwards over history windows pass unrecorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import torch
from einops import rearrange
from torch import Tensor

from .memory import MemoryBank

STREAMS = ("perceptual", "cognitive")
STREAM_MODULES = {"perceptual": "perceptual_stream", "cognitive": "cognitive_stream"}  # the PCMB's attributes


@dataclass(frozen=True)
class StreamRead:
    """One stream at one model call, for each of the call's B rows."""

    timesteps: Tensor  # [B, L] timestep of each slot before the call; slots >= lengths are empty
    lengths: Tensor  # [B] entries before the call (what the call reads)
    attention: (
        Tensor  # [R, B, H, N, L, n] retrieval attention of the R layers: N queries over L slots of n tokens
    )
    timesteps_after: Tensor  # [B, L] after the call's own entry was written (and the bank consolidated)
    lengths_after: Tensor  # [B]

    @property
    def valid(self) -> Tensor:
        """[B, L] bool: the slots that held an entry when the call read the bank."""
        slots = torch.arange(self.timesteps.shape[1], device=self.lengths.device)
        return slots[None] < self.lengths[:, None]

    def token_weights(self) -> Tensor:
        """[B, L, n] attention on each token of each entry, averaged over layers, heads and queries; 0 for
        empty slots. A row with entries sums to 1; a row with an empty bank read nothing (all 0)."""
        weights = self.attention.mean(dim=(0, 2, 3))  # [B, L, n]
        return weights * self.valid[:, :, None]

    def entry_weights(self) -> Tensor:
        """[B, L] attention on each entry (its tokens summed); rows with entries sum to 1."""
        return self.token_weights().sum(-1)

    def token_spread(self) -> Tensor:
        """[B, L] how evenly each query spreads its weight on an entry over the entry's n tokens: the entropy
        of that weight renormalised within the entry, over log n, averaged over layers, heads and queries.
        1: evenly, so every query reads the entry's mean and a token's place (where in the image) is lost;
        0: each query reads one token. NaN for empty slots and single-token entries (the cognitive stream)."""
        p = self._within_entry()  # [R, B, H, N, L, n]
        if p is None:
            return torch.full(self.valid.shape, float("nan"), device=self.attention.device)
        entropy = -(p * p.clamp_min(1e-12).log()).sum(-1)  # [R, B, H, N, L]
        spread = entropy.mean(dim=(0, 2, 3)) / math.log(p.shape[-1])  # [B, L]
        return spread.masked_fill(~self.valid, float("nan"))

    def own_place_weight(self) -> Tensor:
        """[B, L] the share of each query's weight on an entry that goes to the entry's token at the query's
        own place (the same image patch), renormalised within the entry and averaged over layers, heads and
        queries. 1 / n for a read that ignores place, 1 for one that reads each patch's past. NaN for empty
        slots and single-token entries."""
        p = self._within_entry()  # [R, B, H, N, L, n]
        if p is None:
            return torch.full(self.valid.shape, float("nan"), device=self.attention.device)
        own = torch.diagonal(p, dim1=3, dim2=5)  # [R, B, H, L, N]: query i on token i
        return own.mean(dim=(0, 2, 4)).masked_fill(~self.valid, float("nan"))  # [B, L]

    def _within_entry(self) -> Tensor | None:
        """[R, B, H, N, L, n] the attention renormalised within each entry; None for single-token entries."""
        if self.attention.shape[-1] == 1:
            return None
        return self.attention / self.attention.sum(-1, keepdim=True).clamp_min(1e-12)


@dataclass(frozen=True)
class MemoryCall:
    """One model call: the frame the model saw and what each stream with memory read."""

    images: Tensor | None  # [B, 3, H, W] the model's camera input, in [0, 1]; None: a memory step run alone
    timestep: Tensor  # [B] the call's memory timestep (the entry it writes carries it)
    perceptual: StreamRead | None
    cognitive: StreamRead | None


def unwrapped(policy):
    """The ``MemoryVLAPolicy`` itself, also under a PEFT wrapper (a ``--peft`` adapter), whose ``model``
    attribute names the wrapped policy rather than the policy's network."""
    return policy.get_base_model() if hasattr(policy, "get_base_model") else policy


class MemoryProbe:
    """Records every inference call of ``policy`` (a ``MemoryVLAPolicy``, PEFT-wrapped or not) while attached
    (see module doc)."""

    def __init__(self, policy):
        self.model = unwrapped(policy).model
        self.calls: list[MemoryCall] = []
        self._images: Tensor | None = None
        self._pending: dict | None = None
        self._handles = []

    def __enter__(self) -> MemoryProbe:
        memory = self.model.memory
        self._handles = [
            self.model.cognition.register_forward_pre_hook(self._on_images),
            memory.register_forward_pre_hook(self._on_call, with_kwargs=True),
            memory.register_forward_hook(self._on_result),
        ]
        for name in STREAMS:
            stream = getattr(memory, STREAM_MODULES[name])
            if stream is not None:
                for block in stream.retrieval_blocks:
                    self._handles.append(block.register_forward_hook(partial(self._on_read, name)))
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []

    # Hooks, in the order of one call: cognition, memory forward, retrieval layers, memory result.

    def _on_images(self, module, args) -> None:
        self._images = args[0].detach()

    def _on_call(self, module, args, kwargs) -> None:
        state, p = args[0], args[1]
        self._pending = None
        if state is None or p.shape[1] != 1:  # a training window, not an inference call
            return
        banks = {name: getattr(state, name) for name in STREAMS}
        self._pending = {
            "timestep": args[3][:, 0].detach(),
            "before": {name: bank for name, bank in banks.items() if bank is not None},
            "attention": {name: [] for name, bank in banks.items() if bank is not None},
        }

    def _on_read(self, name: str, module, args, output) -> None:
        if self._pending is None:
            return
        x, keys, _, mask = args
        weights = module.attention_weights(x, keys, mask)  # [B, H, N, L*n]
        length = self._pending["before"][name].memory_length
        self._pending["attention"][name].append(rearrange(weights, "b h q (l n) -> b h q l n", l=length))

    def _on_result(self, module, args, output) -> None:
        pending, self._pending = self._pending, None
        images, self._images = self._images, None  # this call's frame: never a later call's
        if pending is None:
            return
        after = output[2]
        reads = {name: None for name in STREAMS}
        for name, before in pending["before"].items():
            bank: MemoryBank = getattr(after, name)
            reads[name] = StreamRead(
                timesteps=before.timesteps.detach().cpu(),
                lengths=before.lengths.detach().cpu(),
                attention=torch.stack(pending["attention"][name]).float().cpu(),
                timesteps_after=bank.timesteps.detach().cpu(),
                lengths_after=bank.lengths.detach().cpu(),
            )
        self.calls.append(
            MemoryCall(
                images=None if images is None else images.float().cpu(),
                timestep=pending["timestep"].cpu(),
                perceptual=reads["perceptual"],
                cognitive=reads["cognitive"],
            )
        )


def entry_spans(calls: list[MemoryCall], stream: str, consolidation: str, row: int = 0) -> list[list[tuple]]:
    """For each call, the span (first, last timestep) of every entry the call read, for one env row.

    An entry written at timestep t spans (t, t); when the bank overflows, "merge" averages the most similar
    adjacent pair into the earlier slot, which then spans both parents; "fifo" drops the oldest. The spans
    are followed from one call's bank to the next, and checked against the bank's own timesteps.
    """
    spans: list[tuple[float, float]] = []
    out = []
    for call in calls:
        read = getattr(call, stream)
        before = read.timesteps[row, : int(read.lengths[row])].tolist()
        if [first for first, _ in spans] != before:
            raise ValueError(
                f"The {stream} bank holds timesteps {before} but the probe followed {spans}: the calls are not "
                "one episode of this row (call policy.reset() between episodes and probe every call)."
            )
        out.append(list(spans))
        t = float(call.timestep[row])
        candidates = [*spans, (t, t)]
        after = read.timesteps_after[row, : int(read.lengths_after[row])].tolist()
        if len(after) < len(candidates):  # one entry left the bank: merged into its predecessor or dropped
            gone = next(i for i, (first, _) in enumerate(candidates) if i >= len(after) or first != after[i])
            if consolidation == "merge":
                candidates[gone - 1] = (candidates[gone - 1][0], candidates[gone][1])
            del candidates[gone]
        spans = candidates
    return out
