"""The vision-language cognition module: backbones, SE compression, LLM and the EOS cognitive token."""

import pytest
import timm
import torch
from safetensors.torch import save_file

from lerobot_policy_memoryvla.cognition import (
    DinoSigLIPBackbone,
    PerceptualCompression,
    VisionLanguageCognition,
    build_featurizer,
    build_llm,
)
from lerobot_policy_memoryvla.presets import PRESETS
from lerobot_policy_memoryvla.processor_memoryvla import (
    MemoryVLAPromptTokenizerStep,
    build_byte_level_tokenizer,
)

TINY = PRESETS["tiny"]


def tiny_backbone() -> DinoSigLIPBackbone:
    torch.manual_seed(0)
    return DinoSigLIPBackbone(
        build_featurizer(TINY["dino_backbone"], TINY["dino_kwargs"], None),
        build_featurizer(TINY["siglip_backbone"], TINY["siglip_kwargs"], None),
    )


def tiny_cognition(llm_config=None) -> VisionLanguageCognition:
    torch.manual_seed(0)
    return VisionLanguageCognition(
        tiny_backbone(), build_llm(llm_config or TINY["llm_config"], None), 32, 32
    ).eval()


def tokenize(tasks, max_length=112, tokenizer=None):
    step = MemoryVLAPromptTokenizerStep(
        tokenizer=tokenizer or build_byte_level_tokenizer(), max_length=max_length
    )
    out = step._tokenize_text(tasks)
    return out["input_ids"], out["attention_mask"]


def test_featurizer_returns_second_to_last_block_without_norm_or_prefix_tokens():
    torch.manual_seed(0)
    full = timm.create_model(
        TINY["dino_backbone"], pretrained=False, num_classes=0, **TINY["dino_kwargs"]
    ).eval()
    pruned = build_featurizer(TINY["dino_backbone"], TINY["dino_kwargs"], None)
    pruned.load_state_dict(full.state_dict(), strict=False)
    assert len(pruned.blocks) == len(full.blocks) - 1
    x = torch.randn(2, 3, 64, 64)
    options = dict(norm=False, intermediates_only=True, output_fmt="NLC")
    (expected,) = full.forward_intermediates(x, indices=[len(full.blocks) - 2], **options)
    (got,) = pruned.eval().forward_intermediates(x, indices=[len(pruned.blocks) - 1], **options)
    assert got.shape == (2, 16, 32)  # 4x4 patches, registers and cls dropped
    torch.testing.assert_close(got, expected)


def test_local_backbone_weights_load(tmp_path):
    torch.manual_seed(3)
    source = timm.create_model(TINY["dino_backbone"], pretrained=False, num_classes=0, **TINY["dino_kwargs"])
    save_file(source.state_dict(), tmp_path / "dino.safetensors")
    loaded = build_featurizer(TINY["dino_backbone"], TINY["dino_kwargs"], str(tmp_path / "dino.safetensors"))
    for name, tensor in loaded.state_dict().items():
        torch.testing.assert_close(tensor, source.state_dict()[name])


def test_backbones_use_their_own_normalisation_and_concatenate_channels():
    backbone = tiny_backbone()
    assert backbone.dino_mean.flatten().tolist() == pytest.approx([0.485, 0.456, 0.406])
    assert backbone.siglip_mean.flatten().tolist() == pytest.approx([0.5, 0.5, 0.5])
    assert backbone.siglip_std.flatten().tolist() == pytest.approx([0.5, 0.5, 0.5])
    tokens = backbone(torch.rand(2, 3, 64, 64))
    assert tokens.shape == (2, 16, 64)  # 32 DINO + 32 SigLIP channels
    # A larger input is resized to the backbones' resolution.
    assert backbone(torch.rand(2, 3, 96, 96)).shape == (2, 16, 64)


def test_mismatched_patch_grids_are_rejected():
    dino = build_featurizer(TINY["dino_backbone"], TINY["dino_kwargs"], None)
    siglip = build_featurizer(TINY["siglip_backbone"], {**TINY["siglip_kwargs"], "patch_size": 8}, None)
    with pytest.raises(ValueError, match="same patch grid"):
        DinoSigLIPBackbone(dino, siglip)


def test_se_compression_shape_and_paper_size():
    se = PerceptualCompression(64, 32, 16)
    assert se(torch.randn(2, 64, 64), (8, 8)).shape == (2, 64, 32)
    with torch.device("meta"):
        paper = PerceptualCompression(1024 + 1152, 256, 32)
    assert sum(p.numel() for p in paper.parameters()) == 1_278_496


def test_cognition_output_shapes():
    cognition = tiny_cognition()
    tokens, mask = tokenize(["pick the cup", "open the drawer"])
    p, c = cognition(torch.rand(2, 3, 64, 64), tokens, mask)
    assert p.shape == (2, 16, 32) and c.shape == (2, 1, 64)


def test_cognitive_token_is_taken_at_eos_under_right_padding():
    cognition = tiny_cognition()
    images = torch.rand(2, 3, 64, 64)
    tokens, mask = tokenize(["go", "pick up the very long named object on the left"])
    p, c = cognition(images, tokens, mask)
    # Changing pad ids (or what sits behind EOS) changes nothing.
    garbage = tokens.clone()
    garbage[~mask.bool()] = 42
    _, c_garbage = cognition(images, garbage, mask)
    torch.testing.assert_close(c_garbage, c)
    # Each row equals the same row run alone (no cross-row or padding effects).
    for row in range(2):
        length = int(mask[row].sum())
        _, c_alone = cognition(
            images[row : row + 1], tokens[row : row + 1, :length], mask[row : row + 1, :length]
        )
        torch.testing.assert_close(c_alone, c[row : row + 1], atol=1e-5, rtol=1e-4)
    # It is the EOS position: moving the text changes it.
    _, c_other = cognition(images, tokenize(["go left", "pick"])[0], tokenize(["go left", "pick"])[1])
    assert not torch.allclose(c_other, c)


def test_any_causal_lm_works():
    gpt2 = {
        "model_type": "gpt2",
        "n_embd": 48,
        "n_layer": 2,
        "n_head": 4,
        "vocab_size": 259,
        "n_positions": 256,
    }
    cognition = tiny_cognition(gpt2)
    tokens, mask = tokenize(["stack the blocks"])
    _, c = cognition(torch.rand(1, 3, 64, 64), tokens, mask)
    assert c.shape == (1, 1, 48)


def test_llm_loads_from_a_local_directory(tmp_path):
    torch.manual_seed(5)
    source = build_llm(TINY["llm_config"], None)
    source.save_pretrained(tmp_path / "llm")
    loaded = build_llm(TINY["llm_config"], str(tmp_path / "llm"))
    for name, tensor in loaded.state_dict().items():
        torch.testing.assert_close(tensor, source.state_dict()[name])
