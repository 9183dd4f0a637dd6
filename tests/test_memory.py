"""The Perceptual-Cognitive Memory Bank: retrieval, fusion, consolidation, batched state."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_policy_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.memory import (
    MemoryBank,
    MemorySpec,
    MemoryState,
    MemoryStream,
    PerceptualCognitiveMemory,
)

D, N = 8, 3


def spec(**fields) -> MemorySpec:
    """The stream settings of a tiny config with ``fields`` (the config's defaults otherwise)."""
    return MemorySpec.from_config(MemoryVLAConfig(preset="tiny", **fields))


def make_stream(memory_length=4, **kwargs) -> MemoryStream:
    torch.manual_seed(0)
    return MemoryStream(D, N, spec(memory_length=memory_length, **kwargs)).eval()


def filled_bank(stream: MemoryStream, entries: torch.Tensor, timesteps) -> MemoryBank:
    """A one-row bank holding `entries` [T, N, D] at `timesteps`, written one by one."""
    bank = stream.empty_bank(1)
    for entry, t in zip(entries, timesteps, strict=True):
        bank = stream.write(bank, entry[None], torch.tensor([float(t)]), torch.tensor([True]))
    return bank


def test_stream_output_shapes():
    stream = make_stream()
    bank = stream.empty_bank(2)
    x = torch.randn(2, N, D)
    fused, bank = stream(bank, x, torch.zeros(2), torch.ones(2, dtype=torch.bool))
    assert fused.shape == (2, N, D)
    assert bank.entries.shape == (2, 4, N, D) and bank.timesteps.shape == (2, 4)
    assert bank.lengths.tolist() == [1, 1]


def test_empty_history_fusion_is_identity_and_read_precedes_write():
    for fusion in ("gate", "add"):
        stream = make_stream(memory_fusion=fusion)
        x = torch.randn(2, N, D)
        fused, bank = stream(stream.empty_bank(2), x, torch.zeros(2), torch.ones(2, dtype=torch.bool))
        assert torch.equal(fused, x)  # the frame never attends to itself
        assert torch.equal(bank.entries[:, 0], x)
        # With history the fused tokens differ from the current ones.
        fused2, _ = stream(bank, torch.randn(2, N, D), torch.ones(2), torch.ones(2, dtype=torch.bool))
        assert not torch.allclose(fused2, x)


def test_merge_consolidation_merges_most_similar_adjacent_pair_keeping_earlier_timestep():
    stream = make_stream(memory_length=4, memory_consolidation="merge")
    basis = torch.eye(D)
    # Entries e0..e3 are orthogonal except e1 ~ e2 (nearly parallel): that pair must be merged.
    entries = torch.stack([basis[0], basis[1], basis[1] + 0.1 * basis[5], basis[3]])[:, None].repeat(1, N, 1)
    bank = filled_bank(stream, entries, [0, 1, 2, 3])
    assert bank.lengths.item() == 4
    new = basis[4][None, None].repeat(1, N, 1)
    bank = stream.write(bank, new, torch.tensor([4.0]), torch.tensor([True]))
    assert bank.lengths.item() == 4
    expected = torch.stack([entries[0], (entries[1] + entries[2]) / 2, entries[3], new[0]])
    torch.testing.assert_close(bank.entries[0], expected)
    assert bank.timesteps[0].tolist() == [0.0, 1.0, 3.0, 4.0]  # merged entry keeps t=1


def test_merge_uses_the_newest_pair_when_it_is_the_most_similar():
    stream = make_stream(memory_length=3, memory_consolidation="merge")
    basis = torch.eye(D)
    entries = torch.stack([basis[0], basis[1], basis[2]])[:, None].repeat(1, N, 1)
    bank = filled_bank(stream, entries, [0, 1, 2])
    new = (basis[2] * 2)[None, None].repeat(1, N, 1)  # parallel to the last entry
    bank = stream.write(bank, new, torch.tensor([3.0]), torch.tensor([True]))
    torch.testing.assert_close(bank.entries[0, 2], (entries[2] + new[0]) / 2)
    assert bank.timesteps[0].tolist() == [0.0, 1.0, 2.0]


def test_fifo_keeps_the_last_L_entries():
    stream = make_stream(memory_length=3, memory_consolidation="fifo")
    entries = torch.randn(7, N, D)
    bank = filled_bank(stream, entries, range(7))
    torch.testing.assert_close(bank.entries[0], entries[-3:])
    assert bank.timesteps[0].tolist() == [4.0, 5.0, 6.0]


@settings(max_examples=30, deadline=None)
@given(
    capacity=st.integers(1, 5),
    writes=st.lists(st.lists(st.booleans(), min_size=3, max_size=3), min_size=1, max_size=14),
    consolidation=st.sampled_from(["merge", "fifo"]),
)
def test_bank_never_exceeds_capacity_and_keeps_time_order(capacity, writes, consolidation):
    stream = make_stream(memory_length=capacity, memory_consolidation=consolidation)
    bank = stream.empty_bank(3)
    written = torch.zeros(3, dtype=torch.long)
    for step, mask in enumerate(writes):
        mask = torch.tensor(mask)
        bank = stream.write(bank, torch.randn(3, N, D), torch.full((3,), float(step)), mask)
        written += mask.long()
        assert torch.equal(bank.lengths, written.clamp(max=capacity))
        for row in range(3):
            times = bank.timesteps[row, : bank.lengths[row]]
            assert torch.all(times[1:] > times[:-1])


def test_write_mask_leaves_rows_untouched():
    stream = make_stream()
    bank = filled_bank(stream, torch.randn(2, N, D), [0, 1])
    bank2 = stream.write(bank, torch.randn(1, N, D), torch.tensor([5.0]), torch.tensor([False]))
    assert torch.equal(bank2.lengths, bank.lengths)
    assert torch.equal(bank2.entries[:, :2], bank.entries[:, :2])


def test_empty_slots_are_masked_out():
    stream = make_stream(memory_length=4)
    bank = filled_bank(stream, torch.randn(2, N, D), [0, 1])
    x = torch.randn(1, N, D)
    retrieved = stream.retrieve(bank, x)
    garbage = bank.entries.clone()
    garbage[:, 2:] = 1e3 * torch.randn_like(garbage[:, 2:])
    times = bank.timesteps.clone()
    times[:, 2:] = 77.0
    corrupted = MemoryBank(garbage, times, bank.lengths)
    torch.testing.assert_close(stream.retrieve(corrupted, x), retrieved, rtol=0, atol=0)


def test_rows_are_independent():
    stream = make_stream(memory_length=4)
    torch.manual_seed(1)
    history = torch.randn(3, 2, N, D)
    bank = stream.empty_bank(2)
    for t in range(3):
        bank = stream.write(bank, history[t], torch.full((2,), float(t)), torch.ones(2, dtype=torch.bool))
    x = torch.randn(2, N, D)
    fused, _ = stream(bank, x, torch.full((2,), 3.0), torch.ones(2, dtype=torch.bool))
    # Row 0 alone, with the same history, gives the same result.
    alone = stream.empty_bank(1)
    for t in range(3):
        alone = stream.write(alone, history[t, :1], torch.tensor([float(t)]), torch.tensor([True]))
    fused_alone, _ = stream(alone, x[:1], torch.tensor([3.0]), torch.tensor([True]))
    torch.testing.assert_close(fused[:1], fused_alone)
    # Changing everything about row 1 does not move row 0.
    other = MemoryBank(bank.entries.clone(), bank.timesteps.clone(), bank.lengths.clone())
    other.entries[1] = torch.randn_like(other.entries[1])
    fused_other, _ = stream(
        other,
        torch.cat([x[:1], torch.randn(1, N, D)]),
        torch.full((2,), 3.0),
        torch.ones(2, dtype=torch.bool),
    )
    torch.testing.assert_close(fused_other[:1], fused[:1])


def test_timestep_encoding_changes_retrieval_only_when_enabled():
    x = torch.randn(1, N, D)
    entries = torch.randn(2, N, D)
    for enabled in (True, False):
        stream = make_stream(memory_timestep_encoding=enabled)
        early = stream.retrieve(filled_bank(stream, entries, [0, 1]), x)
        late = stream.retrieve(filled_bank(stream, entries, [10, 30]), x)
        assert torch.allclose(early, late) != enabled
    assert make_stream(memory_timestep_encoding=False).timestep_encoder is None


def test_gate_starts_near_half_and_add_fusion_averages():
    stream = make_stream(memory_fusion="gate")
    x, h = torch.randn(2, N, D), torch.randn(2, N, D)
    g = torch.sigmoid(stream.gate.proj(torch.cat([x, h], -1)))
    assert torch.allclose(g, torch.full_like(g, 0.5), atol=0.02)
    add = make_stream(memory_fusion="add")
    torch.testing.assert_close(add.fuse(x, h, torch.ones(2, dtype=torch.bool)), (x + h) / 2)


def test_fused_write_stores_fused_tokens():
    raw, fused_writer = make_stream(memory_write="raw"), make_stream(memory_write="fused")
    entries = torch.randn(1, N, D)
    x = torch.randn(1, N, D)
    for stream, stores_fused in ((raw, False), (fused_writer, True)):
        bank = filled_bank(stream, entries, [0])
        fused, bank = stream(bank, x, torch.tensor([1.0]), torch.tensor([True]))
        torch.testing.assert_close(bank.entries[0, 1], (fused if stores_fused else x)[0])


def test_multi_head_retrieval_runs_and_differs_from_single_head():
    x, entries = torch.randn(1, N, D), torch.randn(2, N, D)
    single = make_stream(memory_num_heads=1)
    multi = make_stream(memory_num_heads=2)
    multi.load_state_dict(single.state_dict())
    out1 = single.retrieve(filled_bank(single, entries, [0, 1]), x)
    out2 = multi.retrieve(filled_bank(multi, entries, [0, 1]), x)
    assert out2.shape == out1.shape and not torch.allclose(out1, out2)


def test_history_carries_no_gradient():
    stream = make_stream()
    x = torch.randn(1, N, D, requires_grad=True)
    _, bank = stream(stream.empty_bank(1), x, torch.zeros(1), torch.tensor([True]))
    assert not bank.entries.requires_grad


@pytest.mark.parametrize("parallel", [True, False])
def test_a_later_frames_loss_does_not_reach_an_earlier_frames_tokens(parallel):
    """Entries are detached (the authors' training), through the scan (merging, capacity 2 < 3 frames) and
    through the windows read at once."""
    torch.manual_seed(0)
    settings = spec(memory_length=4 if parallel else 2)
    memory = PerceptualCognitiveMemory(D, N, 2 * D, "both", settings)
    p = torch.randn(1, 3, N, D, requires_grad=True)
    c = torch.randn(1, 3, 1, 2 * D, requires_grad=True)
    t, valid = torch.arange(3.0)[None], torch.ones(1, 3, dtype=torch.bool)
    # No starting state: read at once when nothing consolidates (capacity 4), else scanned
    read_p, read_c, _ = memory(None, p, c, t, valid, [2])
    (read_p.sum() + read_c.sum()).backward()  # the last frame's output only
    for tokens in (p, c):
        assert tokens.grad[:, :2].abs().sum() == 0
        assert tokens.grad[:, 2].abs().sum() > 0  # its own tokens


@pytest.mark.parametrize("memory_type", ["both", "cognitive", "perceptual", "none"])
def test_memory_types(memory_type):
    torch.manual_seed(0)
    memory = PerceptualCognitiveMemory(D, N, 16, memory_type, spec(memory_length=4)).eval()
    state = memory.empty_state(2)
    p, c = torch.randn(2, N, D), torch.randn(2, 1, 16)
    for t in range(3):
        p_out, c_out, state = memory.step(
            state, torch.randn(2, N, D), torch.randn(2, 1, 16), torch.full((2,), float(t))
        )
    p_out, c_out, _ = memory.step(state, p, c, torch.full((2,), 3.0))
    assert torch.equal(p_out, p) == (memory_type in ("cognitive", "none"))
    assert torch.equal(c_out, c) == (memory_type in ("perceptual", "none"))
    assert (memory.perceptual_stream is None) == (memory_type in ("cognitive", "none"))
    assert (memory.cognitive_stream is None) == (memory_type in ("perceptual", "none"))


def test_state_reset_detach_device_and_round_trip():
    memory = PerceptualCognitiveMemory(D, N, 16, "both", spec(memory_length=4)).eval()
    state = memory.empty_state(3)
    for t in range(2):
        _, _, state = memory.step(
            state, torch.randn(3, N, D), torch.randn(3, 1, 16), torch.full((3,), float(t))
        )
    assert state.batch_size == 3
    reset = state.reset_rows(torch.tensor([False, True, False]))
    assert reset.perceptual.lengths.tolist() == [2, 0, 2] and reset.cognitive.lengths.tolist() == [2, 0, 2]
    restored = MemoryState.from_state_dict({k: v.clone() for k, v in state.state_dict().items()})
    for key, value in state.state_dict().items():
        assert torch.equal(restored.state_dict()[key], value)
    moved = state.detach().to("cpu")
    assert moved.perceptual.entries.device.type == "cpu"
    sub = state.select_rows(torch.tensor([2]))
    assert sub.batch_size == 1
    put = reset.put_rows(torch.tensor([1]), state.select_rows(torch.tensor([1])))
    assert put.perceptual.lengths.tolist() == [2, 2, 2]
    with pytest.raises(KeyError, match="perceptual.lengths"):
        MemoryState.from_state_dict(
            {
                "perceptual.entries": state.perceptual.entries,
                "perceptual.timesteps": state.perceptual.timesteps,
            }
        )


@pytest.mark.parametrize(("window", "capacity", "write", "parallel"), [
    (4, 4, "raw", True), (4, 6, "raw", True), (5, 4, "raw", False), (4, 4, "fused", False),
])  # fmt: skip
def test_windows_read_at_once_exactly_as_the_scan_would(window, capacity, write, parallel):
    torch.manual_seed(0)
    settings = spec(memory_length=capacity, memory_write=write)
    memory = PerceptualCognitiveMemory(D, N, 2 * D, "both", settings).eval()
    B = 3
    p, c = torch.randn(B, window, N, D), torch.randn(B, window, 1, 2 * D)
    t = torch.arange(window, dtype=torch.float32).repeat(B, 1) + torch.tensor([[0.0], [3.0], [7.0]])
    valid = torch.ones(B, window, dtype=torch.bool)
    valid[1, :2] = False  # a window that starts before its episode
    valid[2, :1] = False
    state, scan_p, scan_c = memory.empty_state(B), [], []
    for k in range(window):
        p_k, c_k, state = memory.step(state, p[:, k], c[:, k], t[:, k], valid[:, k])
        scan_p.append(p_k)
        scan_c.append(c_k)
    for frames in (list(range(window)), [window - 1], [1, window - 1]):  # all frames, the last, a subset
        # consolidation or fused writes need the scan
        assert (memory._read_at_once(p, c, t, valid, frames) is not None) == parallel
        read_p, read_c, final = memory(None, p, c, t, valid, frames)  # empty banks: at once when possible
        assert final is None
        torch.testing.assert_close(read_p, torch.stack(scan_p, 1)[:, frames], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(read_c, torch.stack(scan_c, 1)[:, frames], atol=1e-5, rtol=1e-5)
