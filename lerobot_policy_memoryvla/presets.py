"""The size presets of ``--policy.preset`` and the LLM architectures they build.

Each preset fills the config fields documented as "preset" that are left at None (an explicit value always
wins); see ``MemoryVLAConfig``. ``paper`` is the paper's network, ``small`` fits one 24 GB GPU, ``cpu`` and
``tiny`` are random-init miniatures of the same architecture that train on a CPU.
"""

from __future__ import annotations

from typing import Any

# The LLaMA-2-7B architecture of the paper, as in meta-llama/Llama-2-7b-hf (its 32000-token vocabulary;
# the Prismatic checkpoints add <PAD> and pad the embedding to 32064 rows).
_LLAMA2_7B = {
    "model_type": "llama",
    "hidden_size": 4096,
    "intermediate_size": 11008,
    "num_hidden_layers": 32,
    "num_attention_heads": 32,
    "num_key_value_heads": 32,
    "vocab_size": 32000,
    "max_position_embeddings": 4096,
    "rms_norm_eps": 1e-5,
    "rope_theta": 10000.0,
    "hidden_act": "silu",
    "tie_word_embeddings": False,
    "bos_token_id": 1,
    "eos_token_id": 2,
}

# HuggingFaceTB/SmolLM2-360M: an open 360M LLaMA-architecture LM (Apache-2.0).
_SMOLLM2_360M = {
    "model_type": "llama",
    "hidden_size": 960,
    "intermediate_size": 2560,
    "num_hidden_layers": 32,
    "num_attention_heads": 15,
    "num_key_value_heads": 5,
    "head_dim": 64,
    "vocab_size": 49152,
    "max_position_embeddings": 8192,
    "rms_norm_eps": 1e-5,
    "rope_theta": 100000.0,
    "hidden_act": "silu",
    "tie_word_embeddings": True,
    "bos_token_id": 0,
    "eos_token_id": 0,
}

# A random-init LLaMA small enough for CPU tests; its vocabulary is the built-in byte-level tokenizer's
# (256 bytes + <s>, </s>, <pad>). Init std ~1/sqrt(width): with the default 0.02 the attention outputs
# are so small at this width that the EOS state hardly depends on the image.
_TINY_LLAMA = {
    "model_type": "llama",
    "hidden_size": 64,
    "intermediate_size": 128,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "num_key_value_heads": 2,
    "vocab_size": 259,
    "max_position_embeddings": 512,
    "rms_norm_eps": 1e-5,
    "rope_theta": 10000.0,
    "hidden_act": "silu",
    "tie_word_embeddings": False,
    "initializer_range": 0.1,
}

# The byte-level tokenizer gives a token per character: the prompt template around the longest official
# instruction of the paper's five Mikasa-Robo tasks (InterceptMedium-VLA-v0) comes to 135 tokens with BOS
# and EOS, RememberColor's to 120. 144 keeps them whole (the cognitive token is read at EOS, and columns
# after it are cropped, so a longer padding costs nothing).
_BYTE_PROMPT_LENGTH = 144

_TINY_VIT = {"img_size": 64, "patch_size": 16, "embed_dim": 32, "depth": 3, "num_heads": 2}  # 4x4 patch grid
# 128 px in 16 px patches: an 8x8 grid. Mikasa-Robo's 4 cm cubes cover about 8x8 pixels of its 128 px
# camera (with the shadow), a quarter of a patch; 8 px patches (the paper's 256 tokens) cost 3.5x the
# training time on a 2-core CPU (2.7 against 0.75 s per step at batch 16 with the memory demo's windows).
_CPU_VIT = {"img_size": 128, "patch_size": 16, "embed_dim": 64, "depth": 3, "num_heads": 4}

PRESETS: dict[str, dict[str, Any]] = {
    # Exactly the paper's network: DINOv2 ViT-L/14-reg4 + SigLIP SO400M/14 at 224 px, LLaMA-2-7B,
    # 256x256 perceptual tokens, DiT-L (24 x 1024, 16 heads) with perception attention, bf16 autocast.
    "paper": {
        "dino_backbone": "vit_large_patch14_reg4_dinov2.lvd142m",
        "dino_kwargs": {"img_size": 224},
        "dino_weights": "timm",
        "siglip_backbone": "vit_so400m_patch14_siglip_224.webli",
        "siglip_kwargs": {},
        "siglip_weights": "timm",
        "image_size": 224,
        "llm_name_or_path": "meta-llama/Llama-2-7b-hf",
        "llm_config": _LLAMA2_7B,
        "tokenizer_max_length": 64,
        "perceptual_dim": 256,
        "dit_hidden_size": 1024,
        "dit_depth": 24,
        "dit_num_heads": 16,
        "dtype": "bfloat16",
    },
    # Fine-tunable on one 24 GB GPU: DINOv2 ViT-S/14-reg4 (22M) + SigLIP2 B/16 at 256 px (93M), both
    # giving a 16x16 grid, SmolLM2-360M, DiT-B (12 x 768, 12 heads).
    "small": {
        "dino_backbone": "vit_small_patch14_reg4_dinov2.lvd142m",
        "dino_kwargs": {"img_size": 224},
        "dino_weights": "timm",
        "siglip_backbone": "vit_base_patch16_siglip_256.v2_webli",
        "siglip_kwargs": {},
        "siglip_weights": "timm",
        "image_size": 256,
        "llm_name_or_path": "HuggingFaceTB/SmolLM2-360M",
        "llm_config": _SMOLLM2_360M,
        "tokenizer_max_length": 64,
        "perceptual_dim": 256,
        "dit_hidden_size": 768,
        "dit_depth": 12,
        "dit_num_heads": 12,
        "dtype": "bfloat16",
    },
    # Random-init miniatures of the same architecture (same timm families, a LLaMA, a DiT) with the
    # built-in byte-level tokenizer: for tests and the CPU demo, nothing is downloaded.
    "tiny": {
        "dino_backbone": "vit_small_patch14_reg4_dinov2",
        "dino_kwargs": _TINY_VIT,
        "dino_weights": None,
        "siglip_backbone": "vit_so400m_patch14_siglip_224",
        "siglip_kwargs": {**_TINY_VIT, "mlp_ratio": 2.0},
        "siglip_weights": None,
        "image_size": 64,
        "llm_name_or_path": None,
        "llm_config": _TINY_LLAMA,
        "tokenizer_max_length": _BYTE_PROMPT_LENGTH,
        "perceptual_dim": 32,
        "dit_hidden_size": 64,
        "dit_depth": 2,
        "dit_num_heads": 4,
        "dtype": "float32",
    },
    # The tiny architecture at the resolution of a real simulator's camera (Mikasa-Robo, 128 px) and a
    # little wider: trains on a 2-core CPU in about an hour. Random init, nothing downloaded.
    "cpu": {
        "dino_backbone": "vit_small_patch14_reg4_dinov2",
        "dino_kwargs": _CPU_VIT,
        "dino_weights": None,
        "siglip_backbone": "vit_so400m_patch14_siglip_224",
        "siglip_kwargs": {**_CPU_VIT, "mlp_ratio": 2.0},
        "siglip_weights": None,
        "image_size": 128,
        "llm_name_or_path": None,
        "llm_config": _TINY_LLAMA,
        "tokenizer_max_length": _BYTE_PROMPT_LENGTH,
        "perceptual_dim": 64,
        "dit_hidden_size": 128,
        "dit_depth": 3,
        "dit_num_heads": 4,
        "dtype": "float32",
    },
}
