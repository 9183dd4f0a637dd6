"""The memory-conditioned DiT action expert: shapes, sizes, diffusion loss, DDIM sampling, CFG."""

import pytest
import torch

from lerobot_policy_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.action_expert import ActionExpert, DiffusionSpec, DiffusionTransformer, DiTSpec

A, T, DC, DP, NP = 7, 8, 16, 12, 5


def make_expert(perception_attention: bool = True, **diffusion) -> ActionExpert:
    torch.manual_seed(0)
    dit = DiTSpec(A, T, DC, DP, 32, 2, 4, 4.0, perception_attention)
    return ActionExpert(dit, DiffusionSpec.from_config(MemoryVLAConfig(preset="tiny", **diffusion)))


def conditions(batch=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, NP, DP, generator=g), torch.randn(batch, 1, DC, generator=g)


def randomize_(module: torch.nn.Module) -> None:
    """Non-zero weights everywhere (the DiT's output layers start at zero)."""
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(std=0.2)


@pytest.mark.parametrize(("perception", "expected"), [(True, 408.8e6), (False, 307.8e6)])
def test_paper_size_parameter_count(perception, expected):
    with torch.device("meta"):
        net = DiffusionTransformer(DiTSpec(7, 16, 4096, 256, 1024, 24, 16, 4.0, perception))
    count = sum(p.numel() for p in net.parameters())
    assert abs(count - expected) / expected < 0.005


def test_shapes_and_zero_initialised_output():
    expert = make_expert()
    p, c = conditions()
    eps = expert.net(torch.randn(3, T, A), torch.tensor([0, 5, 99]), c[:, 0], p)
    assert eps.shape == (3, T, A)
    assert torch.count_nonzero(eps) == 0  # zero-initialised final layer
    for block in expert.net.blocks:
        assert torch.count_nonzero(block.perception_attention.out_proj.weight) == 0


def test_every_layer_norm_of_the_dit_has_the_authors_eps():
    """norm1, norm2, the final norm and the perception attention's affine norm_perception: all eps 1e-6."""
    norms = [m for m in make_expert().net.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == 2 * 3 + 1
    assert [m.eps for m in norms] == [1e-6] * len(norms)
    assert [m.elementwise_affine for m in norms[:3]] == [False, True, False]  # norm1, norm_perception, norm2


def test_perception_attention_reads_the_perceptual_tokens():
    for perception in (True, False):
        expert = make_expert(perception_attention=perception)
        randomize_(expert)
        p, c = conditions()
        x, t = torch.randn(3, T, A), torch.tensor([1, 2, 3])
        changed = not torch.allclose(expert.net(x, t, c[:, 0], p), expert.net(x, t, c[:, 0], p + 1.0))
        assert changed == perception


def test_loss_is_the_epsilon_mse_over_unpadded_chunk_steps():
    expert = make_expert(repeated_diffusion_steps=2)
    randomize_(expert)
    expert.eval()
    p, c = conditions()
    actions = torch.randn(3, T, A)
    pad = torch.zeros(3, T, dtype=torch.bool)
    pad[0, 5:] = True
    pad[2, 1:] = True
    noise, timesteps = torch.randn(2, 3, T, A), torch.randint(0, 100, (2, 3))
    predictions = []
    expert.net.register_forward_hook(lambda module, args, out: predictions.append(out))
    loss = expert.loss(p, c, actions, pad, noise=noise, timesteps=timesteps)
    assert loss.shape == (3,)
    error = ((predictions[0].view(2, 3, T, A) - noise) ** 2).mean(-1)  # [R, B, T]
    valid = (~pad).float()
    expected = ((error * valid).sum(-1) / valid.sum(-1)).mean(0)
    torch.testing.assert_close(loss, expected)


def test_repeated_diffusion_steps_draw_independent_noise():
    expert = make_expert(repeated_diffusion_steps=4)
    randomize_(expert)
    p, c = conditions(batch=1)
    actions = torch.randn(1, T, A)
    noise = torch.randn(4, 1, T, A)
    timesteps = torch.tensor([[3], [30], [60], [90]])
    no_drop = torch.zeros(4, 1, dtype=torch.bool)
    joint = expert.loss(p, c, actions, noise=noise, timesteps=timesteps, drop=no_drop)
    expert.repeated_diffusion_steps = 1
    singles = [
        expert.loss(
            p, c, actions, noise=noise[i : i + 1], timesteps=timesteps[i : i + 1], drop=no_drop[i : i + 1]
        )
        for i in range(4)
    ]
    torch.testing.assert_close(joint, torch.stack(singles).mean(0))
    assert len({round(s.item(), 6) for s in singles}) == 4  # the four draws really differ


def test_condition_dropout_uses_the_unconditional_token_in_training_only():
    expert = make_expert(cfg_dropout=0.999999)
    randomize_(expert)
    p, c = conditions()
    actions = torch.randn(3, T, A)
    draws = dict(noise=torch.randn(4, 3, T, A), timesteps=torch.randint(0, 100, (4, 3)))
    expert.train()
    torch.manual_seed(0)
    dropped = expert.loss(p, c, actions, **draws)
    torch.manual_seed(0)
    torch.testing.assert_close(expert.loss(p, c + 3.0, actions, **draws), dropped)  # c is ignored
    expert.eval()
    assert not torch.allclose(expert.loss(p, c + 3.0, actions, **draws), expert.loss(p, c, actions, **draws))


def test_ddim_sampling_is_deterministic_with_a_generator():
    expert = make_expert()
    randomize_(expert)
    expert.eval()
    p, c = conditions()
    a = expert.sample(p, c, num_inference_steps=10, generator=torch.Generator().manual_seed(7))
    b = expert.sample(p, c, num_inference_steps=10, generator=torch.Generator().manual_seed(7))
    other = expert.sample(p, c, num_inference_steps=10, generator=torch.Generator().manual_seed(8))
    assert a.shape == (3, T, A)
    assert torch.equal(a, b) and not torch.allclose(a, other)
    assert expert.sampler.timesteps.tolist() == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]


def test_cfg_scale_one_is_the_conditional_branch_alone():
    expert = make_expert()
    randomize_(expert)
    expert.eval()
    p, c = conditions()
    noise = torch.randn(3, T, A)
    guided_1 = expert.sample(p, c, cfg_scale=1.0, noise=noise, num_inference_steps=5)
    # The same DDIM loop by hand with the conditional branch only.
    x = noise
    expert.sampler.set_timesteps(5)
    for t in expert.sampler.timesteps:
        x = expert.sampler.step(expert.net(x, t.expand(3), c[:, 0], p), t, x).prev_sample
    torch.testing.assert_close(guided_1, x)
    # The unconditional token matters only when guiding.
    with torch.no_grad():
        expert.net.cognition_embedder.uncondition.add_(5.0)
    torch.testing.assert_close(
        expert.sample(p, c, cfg_scale=1.0, noise=noise, num_inference_steps=5), guided_1
    )
    guided = expert.sample(p, c, cfg_scale=1.5, noise=noise, num_inference_steps=5)
    assert not torch.allclose(guided, guided_1)


def test_cfg_combines_branches_in_one_batched_forward():
    expert = make_expert()
    randomize_(expert)
    expert.eval()
    p, c = conditions()
    calls = []
    expert.net.register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    expert.sample(p, c, cfg_scale=1.5, num_inference_steps=4)
    assert calls == [6, 6, 6, 6]  # 2B rows per denoising step
    calls.clear()
    expert.sample(p, c, cfg_scale=1.0, num_inference_steps=4)
    assert calls == [3, 3, 3, 3]
