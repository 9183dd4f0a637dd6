"""The converter from the authors' MemoryVLA, CogACT and OpenVLA checkpoints.

Synthetic checkpoints carry exactly the authors' key names (from tests/artifacts/official_checkpoint_keys.json,
with fewer blocks) at the tiny preset's sizes; the references below compute the authors' forward passes
directly from those raw tensors, following the authors' checkpoint format (key names, shapes and forward passes).
"""

import json
import math
import re
import subprocess
import sys

import pytest
import timm
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from synthetic import (
    CHUNK,
    DC,
    DP,
    KINDS,
    STATS,
    TINY,
    convert_cli,
    official_shapes,
    pattern,
    save_run,
    synthetic_checkpoint,
)
from transformers import AutoConfig, LlamaForCausalLM

from helpers import BIN, IMAGE_KEY, checkpoint, observation_batch, processors, run
from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy
from lerobot_policy_memoryvla.convert import (
    Checkpoint,
    ConversionError,
    account,
    expected_shapes,
    infer_config,
)
from lerobot_policy_memoryvla.memory import MemoryBank
from lerobot_policy_memoryvla.processor_memoryvla import build_byte_level_tokenizer


def base_config(preset: str = "paper", **overrides) -> MemoryVLAConfig:
    return MemoryVLAConfig.for_camera(
        IMAGE_KEY, preset=preset, device="cpu", image_key=IMAGE_KEY, gripper_index=6, **overrides
    )


# The paper's sizes, on the meta device: every key accounted for, both ways ------------------------------


@pytest.mark.parametrize("kind", list(KINDS))
def test_official_keys_are_all_accounted_for_at_paper_size(kind):
    source, shapes = KINDS[kind], official_shapes(kind)
    config, inferred, _ = infer_config(source, Checkpoint(shapes, None, {}, None, kind), base_config())
    expected = expected_shapes(config)
    result = account(source, shapes, expected)
    assert result.ok, result.report()
    dropped = [k for keys in result.dropped.values() for k in keys]
    assert sorted([*result.mapped, *dropped]) == sorted(shapes)  # every source key: mapped or dropped
    fresh = [k for keys in result.fresh.values() for k in keys]
    filled = [ours for ours, _ in result.mapped.values()]
    assert sorted([*filled, *fresh]) == sorted(expected)  # every key of ours: filled or fresh
    assert inferred["llm_config"]["vocab_size"] == 32064  # Prismatic's padded vocabulary
    assert len(dropped) == {"memoryvla": 44, "cogact": 46, "openvla": 44}[source]
    assert not fresh if source == "memoryvla" else fresh


# Synthetic checkpoints at tiny size ----------------------------------------------------------------------


def test_synthetic_checkpoints_use_the_official_names():
    for kind in KINDS:
        synthetic = {pattern(k) for k in synthetic_checkpoint(kind)}
        assert synthetic == {pattern(k) for k in official_shapes(kind)}, kind


@pytest.fixture(scope="module")
def converted_memoryvla(tmp_path_factory):
    root = tmp_path_factory.mktemp("memoryvla")
    raw = synthetic_checkpoint("MemoryVLA")
    save_run(root / "run", raw, STATS)
    assert convert_cli("memoryvla", root / "run", root / "out") == 0
    return raw, root / "out"


# References: the authors' forward passes from the raw tensors --------------------------------------------


def sinusoid(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def reference_memory_step(raw, prefix, entries, timesteps, x):
    """One stream, one row: retrieval (single head, post-LN), then the authors' gate s*x + (1-s)*H.
    entries [L, N, D], timesteps [L], x [N, D]."""
    w = {k[len(prefix) + 1 :]: v for k, v in raw.items() if k.startswith(prefix + ".")}
    D = x.shape[-1]

    def lin(name, v):
        return F.linear(v, w[f"{name}.weight"], w[f"{name}.bias"])

    pe = lin("timestep_encoder.mlp.2", F.silu(lin("timestep_encoder.mlp.0", sinusoid(timesteps, D // 4))))
    keys = (entries + pe[:, None]).flatten(0, 1)  # [L*N, D]
    values = entries.flatten(0, 1)
    h = x
    for i in range(2):
        b = f"retrieval_blocks.{i}"
        scores = lin(f"{b}.q_proj", h) @ lin(f"{b}.k_proj", keys).T / math.sqrt(D)
        h = F.layer_norm(
            h + scores.softmax(-1) @ lin(f"{b}.v_proj", values),
            (D,),
            w[f"{b}.attn_norm.weight"],
            w[f"{b}.attn_norm.bias"],
        )
        ffn = lin(f"{b}.ffn.2", F.gelu(lin(f"{b}.ffn.0", h)))
        h = F.layer_norm(h + ffn, (D,), w[f"{b}.ffn_norm.weight"], w[f"{b}.ffn_norm.bias"])
    s = torch.sigmoid(lin("gate_fusion_blocks.proj", torch.cat([x, h], dim=-1)))
    return s * x + (1 - s) * h


def reference_dit(raw, noisy, t, c, perception, heads=4):
    """The authors' DiT: noisy [B, T, A], t [B], c [B, d_c], perception [B, N, d_p] or None -> eps."""
    w = {k[len("action_model.net.") :]: v for k, v in raw.items() if k.startswith("action_model.net.")}

    def lin(name, v):
        return F.linear(v, w[f"{name}.weight"], w[f"{name}.bias"])

    def attention(q, k, v):  # [B, S, H*d] -> heads -> [B, S, H*d]
        split = [z.unflatten(-1, (heads, -1)).transpose(1, 2) for z in (q, k, v)]
        return F.scaled_dot_product_attention(*split).transpose(1, 2).flatten(2)

    hidden = w["positional_embedding"].shape[1]
    cond = lin("t_embedder.mlp.2", F.silu(lin("t_embedder.mlp.0", sinusoid(t, 256)))) + lin(
        "z_embedder.linear", c
    )
    x = torch.cat([cond[:, None], lin("x_embedder.linear", noisy)], dim=1) + w["positional_embedding"]
    per = lin("per_token_embedder.linear", perception) if perception is not None else None
    depth = 1 + max(int(m.group(1)) for k in w if (m := re.match(r"blocks\.(\d+)\.", k)))
    for i in range(depth):
        b = f"blocks.{i}"
        q, k, v = lin(f"{b}.attn.qkv", F.layer_norm(x, (hidden,), eps=1e-6)).chunk(3, dim=-1)
        x = x + lin(f"{b}.attn.proj", attention(q, k, v))
        if per is not None:
            h = F.layer_norm(x, (hidden,), w[f"{b}.norm3.weight"], w[f"{b}.norm3.bias"], eps=1e-6)
            wq, wk, wv = w[f"{b}.per_attn.in_proj_weight"].chunk(3)
            bq, bk, bv = w[f"{b}.per_attn.in_proj_bias"].chunk(3)
            out = attention(F.linear(h, wq, bq), F.linear(per, wk, bk), F.linear(per, wv, bv))
            x = x + lin(f"{b}.per_attn.out_proj", out)
        x = x + lin(
            f"{b}.mlp.fc2",
            F.gelu(lin(f"{b}.mlp.fc1", F.layer_norm(x, (hidden,), eps=1e-6)), approximate="tanh"),
        )
    return lin("final_layer.linear", F.layer_norm(x, (hidden,), eps=1e-6))[:, 1:]


def reference_cognition(raw, images, tokens, mask):
    """Raw visual tokens (second-to-last block, DINO first), SE perceptual tokens and the LLM's hidden state
    at EOS for the sequence [BOS, projected patches, prompt] without padding."""
    feats = []
    for name, prefix in (("dino", "dino_featurizer"), ("siglip", "siglip_featurizer")):
        model = timm.create_model(
            TINY[f"{name}_backbone"], pretrained=False, num_classes=0, **TINY[f"{name}_kwargs"]
        )
        model.load_state_dict({k.split(f"{prefix}.", 1)[1]: v for k, v in raw.items() if f".{prefix}." in k})
        mean, std = (
            ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)) if name == "dino" else ((0.5,) * 3, (0.5,) * 3)
        )
        x = (images - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)
        (f,) = model.forward_intermediates(
            x, indices=[len(model.blocks) - 2], norm=False, output_fmt="NLC", intermediates_only=True
        )
        feats.append(f)
    visual = torch.cat(feats, dim=-1)  # [B, 16, 64]
    grid = visual.transpose(1, 2).unflatten(-1, (4, 4))  # [B, C, 4, 4]
    x = F.relu(F.conv2d(grid, raw["per_compr.reduce.weight"]))
    s = F.relu(
        F.conv2d(
            x.mean((2, 3), keepdim=True), raw["per_compr.excite.1.weight"], raw["per_compr.excite.1.bias"]
        )
    )
    s = torch.sigmoid(F.conv2d(s, raw["per_compr.excite.3.weight"], raw["per_compr.excite.3.bias"]))
    p = F.conv2d(x * s, raw["per_compr.expand.weight"]).flatten(2).transpose(1, 2)
    projected = visual
    for i in (0, 2, 4):
        projected = F.linear(
            projected, raw[f"projector.projector.{i}.weight"], raw[f"projector.projector.{i}.bias"]
        )
        projected = F.gelu(projected) if i < 4 else projected
    llm = LlamaForCausalLM(AutoConfig.for_model(**TINY["llm_config"]))
    llm.load_state_dict(
        {k[len("llm_backbone.llm.") :]: v for k, v in raw.items() if k.startswith("llm_backbone.")}
    )
    cs = []
    for row in range(images.shape[0]):
        n = int(mask[row].sum())
        embeds = llm.model.embed_tokens(tokens[row, :n])
        inputs = torch.cat([embeds[:1], projected[row], embeds[1:]])[None]
        cs.append(llm.model(inputs_embeds=inputs).last_hidden_state[0, -1])
    return p, torch.stack(cs)[:, None]


# The converted policy reproduces the authors' forward passes ---------------------------------------------


def test_memoryvla_conversion_reproduces_the_authors_forward(converted_memoryvla):
    raw, output = converted_memoryvla
    policy = MemoryVLAPolicy.from_pretrained(output)
    model = policy.model
    assert policy.config.converted_from.startswith("memoryvla:")
    torch.manual_seed(0)
    # Cognitive and perceptual tokens.
    pre = processors(policy.config)[0]
    batch = pre(observation_batch(policy.config, 2, seed=3))
    tokens, mask = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    with torch.no_grad():
        p, c = model.cognition(batch[IMAGE_KEY], tokens, mask)
        p_ref, c_ref = reference_cognition(raw, batch[IMAGE_KEY], tokens, mask)
    torch.testing.assert_close(p, p_ref, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(c, c_ref, atol=1e-4, rtol=1e-4)
    # One memory step per stream, on a bank of three entries.
    for stream, prefix, n, d in (
        (model.memory.perceptual_stream, "per_mem_bank", 16, DP),
        (model.memory.cognitive_stream, "cog_mem_bank", 1, DC),
    ):
        entries, times, x = torch.randn(3, n, d), torch.tensor([0.0, 2.0, 5.0]), torch.randn(n, d)
        bank = MemoryBank(
            entries=torch.cat([entries, torch.zeros(16 - 3, n, d)])[None],
            timesteps=torch.cat([times, torch.zeros(13)])[None],
            lengths=torch.tensor([3]),
        )
        with torch.no_grad():
            fused, _ = stream(bank, x[None], torch.tensor([6.0]), torch.tensor([True]))
        torch.testing.assert_close(
            fused[0], reference_memory_step(raw, prefix, entries, times, x), atol=1e-4, rtol=1e-4
        )
    # One DiT noise prediction.
    noisy, t = torch.randn(2, CHUNK, 7), torch.tensor([3, 77])
    cond, perception = torch.randn(2, DC), torch.randn(2, 16, DP)
    with torch.no_grad():
        eps = model.action_expert.net(noisy, t, cond, perception)
    torch.testing.assert_close(eps, reference_dit(raw, noisy, t, cond, perception), atol=1e-4, rtol=1e-4)


def test_converted_checkpoint_runs_through_the_lerobot_pipelines(converted_memoryvla):
    from lerobot.policies.factory import make_pre_post_processors

    _, output = converted_memoryvla
    policy = MemoryVLAPolicy.from_pretrained(output)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(output))
    with torch.inference_mode():
        action = post(policy.select_action(pre(observation_batch(policy.config, 2))))
    assert action.shape == (2, 7) and torch.isfinite(action).all()
    # The authors' gripper (0 closed, 1 open) goes to LeRobot's LIBERO env as +1 closed, -1 open.
    assert set(action[:, 6].tolist()) <= {1.0, -1.0}
    stats = json.loads((output / "policy_postprocessor.json").read_text())
    assert [s["registry_name"] for s in stats["steps"]][-2] == "memoryvla_binarize_gripper"
    # Evaluated as the authors evaluate: the centre crop of the trained-with random crops, and their DDIM.
    assert "memoryvla_center_crop" in [type(step)._registry_name for step in pre.steps]
    sampler = policy.model.action_expert.sampler
    sampler.set_timesteps(policy.config.num_inference_steps)
    assert sampler.timesteps.tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert (policy.config.timestep_spacing, policy.config.clip_sample) == ("leading", False)


def test_cogact_conversion_keeps_its_vlm_and_dit(tmp_path):
    raw = synthetic_checkpoint("CogACT (DiT-L)", seed=1)
    save_run(tmp_path / "run", raw, STATS)
    assert convert_cli("cogact", tmp_path / "run", tmp_path / "out") == 0
    policy = MemoryVLAPolicy.from_pretrained(tmp_path / "out")
    assert (policy.config.timestep_spacing, policy.config.clip_sample) == ("leading", False)  # CogACT's DDIM
    model = policy.model
    noisy, t, cond = torch.randn(2, CHUNK, 7), torch.tensor([5, 50]), torch.randn(2, DC)
    with torch.no_grad():  # fresh perception attention starts as a no-op: CogACT's DiT exactly
        eps = model.action_expert.net(noisy, t, cond, torch.randn(2, 16, DP))
    torch.testing.assert_close(eps, reference_dit(raw, noisy, t, cond, None), atol=1e-4, rtol=1e-4)
    images = torch.rand(1, 3, 64, 64)
    tokens, mask = torch.tensor([[256, 70, 71, 72, 257, 258]]), torch.tensor([[1, 1, 1, 1, 1, 0]])
    with torch.no_grad():
        _, c = model.cognition(images, tokens, mask)
    raw_with_se = {
        **raw,
        **{k: v for k, v in synthetic_checkpoint("MemoryVLA").items() if k.startswith("per_compr.")},
    }
    torch.testing.assert_close(
        c, reference_cognition(raw_with_se, images, tokens, mask)[1], atol=1e-4, rtol=1e-4
    )


def test_openvla_hf_layout_folder(tmp_path):
    from safetensors.torch import save_file

    raw = synthetic_checkpoint("OpenVLA/Prismatic (full)", seed=2)
    renames = [
        ("vision_backbone.dino_featurizer.", "vision_backbone.featurizer."),
        ("vision_backbone.siglip_featurizer.", "vision_backbone.fused_featurizer."),
        ("llm_backbone.llm.", "language_model."),
        ("projector.projector.0.", "projector.fc1."),
        ("projector.projector.2.", "projector.fc2."),
        ("projector.projector.4.", "projector.fc3."),
    ]
    hf = {}
    for key, value in raw.items():
        for old, new in renames:
            key = key.replace(old, new)
        hf[re.sub(r"\.ls(\d)\.gamma$", r".ls\1.scale_factor", key)] = value.contiguous()
    (tmp_path / "hf").mkdir()
    keys = sorted(hf)
    save_file(
        {k: hf[k] for k in keys[: len(keys) // 2]}, tmp_path / "hf" / "model-00001-of-00002.safetensors"
    )
    save_file(
        {k: hf[k] for k in keys[len(keys) // 2 :]}, tmp_path / "hf" / "model-00002-of-00002.safetensors"
    )
    assert convert_cli("openvla", tmp_path / "hf", tmp_path / "out") == 0
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    assert (config["timestep_spacing"], config["clip_sample"]) == ("trailing", True)  # a new DiT: ours
    with pytest.raises(ValueError, match=r"normalizer_processor' has no \['action.q01', 'action.q99'\]"):
        MemoryVLAPolicy.from_pretrained(tmp_path / "out")  # no statistics: not for evaluation as it is
    # Training on a dataset replaces the statistics (lerobot-train passes them): it loads.
    stats = {"action": {k: torch.zeros(7) for k in ("q01", "q99", "min", "max", "mean", "std")}}
    state = MemoryVLAPolicy.from_pretrained(tmp_path / "out", dataset_stats=stats).state_dict()
    ls = "model.cognition.vision_backbone.dino_featurizer.blocks.0.ls1.gamma"
    torch.testing.assert_close(state[ls], raw["vision_backbone.dino_featurizer.blocks.0.ls1.gamma"])
    torch.testing.assert_close(
        state["model.cognition.projector.4.weight"], raw["projector.projector.4.weight"]
    )


# What the run folder says -----------------------------------------------------------------------------------


def run_folder(tmp_path, run_config: dict | None = None, statistics=STATS):
    save_run(tmp_path / "run", synthetic_checkpoint("MemoryVLA"), statistics)
    if run_config is not None:
        (tmp_path / "run" / "config.json").write_text(json.dumps(run_config))
    return tmp_path / "run"


@pytest.mark.parametrize(
    ("run_config", "expected"),
    [
        ({"vla": {"update_fused": True, "consolidate_type": "fifo", "mem_length": 8}}, ("fused", "fifo", 8)),
        ({"update_fused": False, "consolidate_type": "tome"}, ("raw", "merge", 16)),
    ],
)
def test_the_run_config_sets_what_the_tensors_cannot_tell(tmp_path, run_config, expected):
    assert convert_cli("memoryvla", run_folder(tmp_path, run_config), tmp_path / "out") == 0
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    assert (config["memory_write"], config["memory_consolidation"], config["memory_length"]) == expected


@pytest.mark.parametrize(
    ("run_config", "named"),
    [
        ({"fusion_type": "add"}, "fusion_type='add'"),  # the tensors hold a gate
        ({"vla": {"use_timestep_pe": False}}, "use_timestep_pe=False"),
        ({"retrieval_layers": 3}, "retrieval_layers=3"),  # the tensors hold 2
        ({"consolidate_type": "kmeans"}, "consolidate_type='kmeans'"),
    ],
)
def test_a_run_config_that_contradicts_the_tensors_is_an_error(tmp_path, run_config, named):
    with pytest.raises(ValueError, match=re.escape(named)):
        convert_cli("memoryvla", run_folder(tmp_path, run_config), tmp_path / "out", "--dry-run")


def test_the_tokenizer_is_loaded_and_checked_before_anything_is_written(tmp_path):
    source = run_folder(tmp_path)
    with pytest.raises(OSError, match="tokenizer"):
        convert_cli("memoryvla", source, tmp_path / "out", "--tokenizer", str(tmp_path / "absent"))
    assert not (tmp_path / "out").exists()
    # A tokenizer with more tokens than the LLM embeds is not the checkpoint's.
    big = build_byte_level_tokenizer()
    big.add_tokens([f"<extra_{i}>" for i in range(10)])
    big.save_pretrained(tmp_path / "big")
    with pytest.raises(ValueError, match="269 tokens but the checkpoint's LLM embeds 259"):
        convert_cli("memoryvla", source, tmp_path / "out", "--tokenizer", str(tmp_path / "big"))
    assert not (tmp_path / "out").exists()


def test_the_source_folders_own_tokenizer_is_used(tmp_path):
    source = run_folder(tmp_path)
    own = build_byte_level_tokenizer()
    own.bos_token, own.eos_token = own.eos_token, own.bos_token  # distinguishable from the default
    own.save_pretrained(source)
    assert convert_cli("memoryvla", source, tmp_path / "out") == 0
    state = load_file(tmp_path / "out" / "policy_preprocessor_step_2_memoryvla_prompt_tokenizer.safetensors")
    assert state["special_token_ids"][:2].tolist() == [own.bos_token_id, own.eos_token_id]
    assert json.loads((tmp_path / "out" / "config.json").read_text())["tokenizer_name_or_path"] == str(source)


@pytest.mark.parametrize(
    ("dataset", "sent"),
    [("libero_spatial_no_noops", [1.0, -1.0]), ("bridge_orig", [-1.0, 1.0]), ("fractal20220817_data", None)],
)
def test_the_gripper_is_sent_in_the_convention_of_the_dataset_s_env(tmp_path, dataset, sent):
    """The authors' data: 0 closed, 1 open. LeRobot's LIBERO env closes at +1; SimplerEnv's WidowX opens
    at +1 (never inverted); other datasets keep their own values."""
    source = run_folder(tmp_path, statistics={dataset: STATS["libero_spatial_no_noops"]})
    assert convert_cli("memoryvla", source, tmp_path / "out") == 0
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    assert config["gripper_env_values"] == sent


# Strictness ----------------------------------------------------------------------------------------------


def test_dry_run_prints_the_accounting_and_writes_nothing(tmp_path, capsys):
    save_run(tmp_path / "run", synthetic_checkpoint("MemoryVLA"))
    assert convert_cli("memoryvla", tmp_path / "run", tmp_path / "out", "--dry-run") == 0
    out = capsys.readouterr().out
    assert (
        re.search(r"mapped: \d+ tensors", out)
        and "missing: 0" in out
        and "unexpected: 0" in out
        and "wrong shape: 0" in out
    )
    assert "inferred from the tensors:" in out and "dit_depth=2" in out and "assumed" in out
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("damage", ["unexpected", "missing", "wrong_shape"])
def test_any_unaccounted_key_is_an_error_that_names_it(tmp_path, capsys, damage):
    raw = synthetic_checkpoint("MemoryVLA")
    key = "cog_mem_bank.retrieval_blocks.1.ffn.0.bias"
    if damage == "unexpected":
        raw["cog_mem_bank.extra_block.weight"] = torch.zeros(3)
    elif damage == "missing":
        del raw[key]
    else:
        raw[key] = torch.zeros(5)
    save_run(tmp_path / "run", raw)
    assert convert_cli("memoryvla", tmp_path / "run", tmp_path / "out", "--dry-run") == 1
    err = capsys.readouterr().err
    named = {
        "unexpected": "cog_mem_bank.extra_block.weight",
        "missing": "memory.cognitive_stream.retrieval_blocks.1.ffn.0.bias",
        "wrong_shape": key,
    }[damage]
    assert "Conversion refused" in err and named in err
    with pytest.raises(ConversionError):
        from lerobot_policy_memoryvla.convert import convert, open_checkpoint

        convert(
            "memoryvla",
            open_checkpoint(tmp_path / "run"),
            tmp_path / "out",
            base_config("tiny"),
            log=lambda s: None,
        )


def test_dry_run_does_not_load_the_tensors(tmp_path):
    """A checkpoint of 1 GiB is checked without reading it: the .pt is memory-mapped."""
    raw = synthetic_checkpoint("MemoryVLA")
    raw["ema_diffusion.net.big"] = torch.zeros(256, 1024, 1024)  # 1 GiB, dropped on purpose
    save_run(tmp_path / "run", raw)
    script = (
        "import resource, sys\n"
        "from lerobot_policy_memoryvla.convert import main\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024\n"
        f"code = main(['memoryvla', {str(tmp_path / 'run')!r}, {str(tmp_path / 'out')!r}, '--preset', 'tiny', "
        f"'--camera-key', {IMAGE_KEY!r}, '--image-size', '64', '--dry-run'])\n"
        "print('growth_mib', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before)\n"
        "sys.exit(code)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    growth = float(re.search(r"growth_mib ([-\d.]+)", result.stdout).group(1))
    assert growth < 256, f"peak RSS grew by {growth:.0f} MiB: the 1 GiB tensor was read"


@pytest.mark.slow
def test_lerobot_eval_and_lerobot_train_run_a_converted_checkpoint(converted_memoryvla, tmp_path):
    from lerobot_policy_memoryvla.envs import MemorySuiteEnv, record

    _, output = converted_memoryvla
    run(
        str(BIN / "lerobot-eval"),
        f"--policy.path={output}",
        "--policy.device=cpu",
        "--env.type=memory_suite",
        "--env.task=ShellGame",
        "--env.image_size=64",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        f"--output_dir={tmp_path / 'eval'}",
    )
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    record(MemorySuiteEnv(task="ShellGame"), 2, tmp_path / "data", repo_id="local/data", progress=False)
    run(
        str(BIN / "lerobot-train"),
        f"--policy.path={output}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--dataset.repo_id=local/data",
        f"--dataset.root={tmp_path / 'data'}",
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--save_freq=2",
        "--wandb.enable=false",
        f"--output_dir={tmp_path / 'train'}",
    )
    assert (checkpoint(tmp_path / "train") / "model.safetensors").is_file()
