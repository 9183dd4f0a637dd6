"""Property tests of the batched memory bank against a plain per-row reference kept here: random
sequences of writes (with per-row write masks), per-row resets and the consolidations they trigger."""

import torch
import torch.nn.functional as F
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lerobot_policy_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.memory import MemorySpec, MemoryStream

B, N, D = 3, 2, 4

operations = st.lists(
    st.one_of(
        st.tuples(st.just("write"), st.lists(st.booleans(), min_size=B, max_size=B)),
        st.tuples(st.just("reset"), st.lists(st.booleans(), min_size=B, max_size=B)),
    ),
    min_size=1,
    max_size=25,
)


class ReferenceRow:
    """One env row's bank as a list of (timestep, entry [N, D]), consolidated the textbook way."""

    def __init__(self, capacity: int, consolidation: str):
        self.capacity, self.consolidation = capacity, consolidation
        self.items: list[tuple[float, torch.Tensor]] = []

    def write(self, t: float, entry: torch.Tensor):
        """Appends; returns the merged pair's parents and position when a merge happened."""
        self.items.append((t, entry.double()))
        if len(self.items) <= self.capacity:
            return None
        if self.consolidation == "fifo":
            self.items.pop(0)
            return None
        similarity = [
            F.cosine_similarity(a, b, dim=-1).mean().item()
            for (_, a), (_, b) in zip(self.items[:-1], self.items[1:], strict=True)
        ]
        ranked = sorted(similarity, reverse=True)
        # float32 (the bank) and float64 (here) may order a near tie differently: not a bug.
        assume(len(ranked) < 2 or ranked[0] - ranked[1] > 1e-5)
        i = similarity.index(ranked[0])
        (t_i, a), (_, b) = self.items[i], self.items[i + 1]
        self.items[i : i + 2] = [(t_i, (a + b) / 2)]
        return i, a, b


@settings(max_examples=60, deadline=None)
@given(
    capacity=st.integers(1, 5),
    consolidation=st.sampled_from(["merge", "fifo"]),
    ops=operations,
    seed=st.integers(0, 2**16),
)
def test_bank_matches_a_per_row_reference(capacity, consolidation, ops, seed):
    torch.manual_seed(0)
    stream = MemoryStream(
        D,
        N,
        MemorySpec.from_config(
            MemoryVLAConfig(preset="tiny", memory_length=capacity, memory_consolidation=consolidation)
        ),
    )
    generator = torch.Generator().manual_seed(seed)
    bank = stream.empty_bank(B)
    reference = [ReferenceRow(capacity, consolidation) for _ in range(B)]
    written_since_reset = [0] * B
    for step, (kind, mask) in enumerate(ops):
        mask_t = torch.tensor(mask)
        if kind == "reset":
            bank = bank.reset_rows(mask_t)
            for row in range(B):
                if mask[row]:
                    reference[row].items.clear()
                    written_since_reset[row] = 0
            continue
        x = torch.randn(B, N, D, generator=generator)
        bank = stream.write(bank, x, torch.full((B,), float(step)), mask_t)
        for row in range(B):
            if not mask[row]:
                continue
            written_since_reset[row] += 1
            merged = reference[row].write(float(step), x[row])
            if merged is not None:  # a merge never leaves the convex hull of its two parents
                i, a, b = merged
                value = bank.entries[row, i].double()
                assert torch.all(value >= torch.minimum(a, b) - 1e-6)
                assert torch.all(value <= torch.maximum(a, b) + 1e-6)
        for row in range(B):
            items = reference[row].items
            length = int(bank.lengths[row])
            assert length == len(items) == min(written_since_reset[row], capacity)
            assert bank.timesteps[row, :length].tolist() == [t for t, _ in items]
            if items:
                expected = torch.stack([e for _, e in items]).float()
                torch.testing.assert_close(bank.entries[row, :length], expected, atol=1e-5, rtol=1e-5)


@settings(max_examples=40, deadline=None)
@given(capacity=st.integers(1, 6), writes=st.integers(1, 20), seed=st.integers(0, 2**16))
def test_fifo_keeps_exactly_the_last_L(capacity, writes, seed):
    stream = MemoryStream(
        D,
        N,
        MemorySpec.from_config(
            MemoryVLAConfig(preset="tiny", memory_length=capacity, memory_consolidation="fifo")
        ),
    )
    generator = torch.Generator().manual_seed(seed)
    entries = torch.randn(writes, 1, N, D, generator=generator)
    bank = stream.empty_bank(1)
    for t in range(writes):
        bank = stream.write(bank, entries[t], torch.tensor([float(t)]), torch.tensor([True]))
    kept = min(writes, capacity)
    assert bank.timesteps[0, :kept].tolist() == [float(t) for t in range(writes - kept, writes)]
    assert torch.equal(bank.entries[0, :kept], entries[writes - kept :, 0])
