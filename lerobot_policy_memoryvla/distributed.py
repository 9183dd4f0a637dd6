"""Training on several GPUs or nodes through Accelerate (``accelerate launch ... lerobot-train``).

Three things the policy does for it:

* FSDP units: the repeated blocks that ``fsdp_transformer_layer_cls_to_wrap`` names in
  ``configs/accelerate/fsdp_*.yaml`` (DiT blocks, LLM decoder layers, ViT blocks, the PCMB); ``fsdp_units`` lists the
  modules an FSDP auto-wrap by those class names shards and what is left in the root unit.
* RAM-efficient construction: with ``fsdp_cpu_ram_efficient_loading: true`` Accelerate broadcasts rank 0's
  weights to the other ranks (``fsdp_sync_module_states: true``). The policy then builds its parameters
  on those ranks as uninitialised storage that the OS maps lazily (no host RAM until written) and reads no
  weight file there, so 8 ranks on one node hold one copy of the weights in host memory, not 8.
* FSDP mixed precision: the blocks compute in bf16, gradients are reduced and buffers kept in fp32
  (``fp32_fsdp_reductions_and_buffers``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections import defaultdict

import torch
from accelerate import init_empty_weights
from accelerate.state import AcceleratorState, is_initialized
from timm.models import VisionTransformer
from torch import nn


def loads_weights_elsewhere() -> bool:
    """True on the ranks that receive their weights from local rank 0 (FSDP with RAM-efficient loading)."""
    fsdp = os.environ.get("ACCELERATE_USE_FSDP", "false").lower() == "true"
    efficient = os.environ.get("FSDP_CPU_RAM_EFFICIENT_LOADING", "false").lower() == "true"
    return fsdp and efficient and int(os.environ.get("LOCAL_RANK", "0")) != 0


def fp32_fsdp_reductions_and_buffers() -> None:
    """Under FSDP, keeps gradient reduction and buffers in fp32 while the blocks compute in the autocast
    dtype, as the authors trained (fp32 reductions and buffers under bf16 FSDP).

    Accelerate builds FSDP's ``MixedPrecision`` with all three dtypes (parameters, reduction, buffers) set to
    its mixed precision, which lerobot-train takes from ``--policy.dtype``, and no accelerate config file can
    say otherwise. bf16 buffers would change the network: LLaMA's rotary frequencies (``inv_freq``) would be
    rounded to bf16 in training but not at evaluation, a phase error that grows with the token position.
    Called while the policy is built, which lerobot-train does after creating its Accelerator and before
    ``accelerator.prepare`` wraps the policy; does nothing without an FSDP plugin.
    """
    if not is_initialized():
        return
    plugin = getattr(AcceleratorState(), "fsdp_plugin", None)
    precision = None if plugin is None else plugin.mixed_precision_policy
    if precision is None:
        return
    updates = {"reduce_dtype": torch.float32}
    if hasattr(precision, "buffer_dtype"):  # FSDP1; FSDP2 (MixedPrecisionPolicy) never casts buffers
        updates["buffer_dtype"] = torch.float32
    plugin.mixed_precision_policy = dataclasses.replace(precision, **updates)
    logging.info("FSDP mixed precision: %s", plugin.mixed_precision_policy)


def lazy_parameters():
    """Context for building a module whose parameters are placeholders (buffers are built as usual, so
    computed constants such as normalisation statistics and rotary frequencies are right on every rank);
    call ``materialise_lazily`` on the module afterwards."""
    return init_empty_weights(include_buffers=False)


def materialise_lazily(module: nn.Module) -> nn.Module:
    """Replaces the meta parameters of ``module`` by uninitialised CPU storage (untouched pages cost no
    RAM), keeping ``requires_grad``; the values arrive from rank 0 when FSDP syncs the module states."""
    for sub in module.modules():
        for name, param in list(sub.named_parameters(recurse=False)):
            if param.is_meta:
                storage = torch.empty(param.shape, dtype=param.dtype, device="cpu")
                sub.register_parameter(name, nn.Parameter(storage, requires_grad=param.requires_grad))
    return module


def fsdp_unit_classes(policy: nn.Module) -> list[str]:
    """Class names of the blocks to wrap as FSDP units: the DiT block, the LLM's decoder layer (its
    ``_no_split_modules``), the ViT blocks of both featurizers and the PCMB (426M parameters at the paper's
    size, nearly all in the cognitive stream). The PCMB exists with every ``memory_type`` (without memory it
    has no parameters), so one FSDP config serves all of them; every use of its weights goes through its
    ``forward``, which is where FSDP gathers a unit's parameters."""
    model = policy.model
    names = [type(model.action_expert.net.blocks[0]).__name__, type(model.memory).__name__]
    names += list(getattr(model.cognition.llm, "_no_split_modules", None) or [])
    for featurizer in model.cognition.vision_backbone.featurizers.values():
        if isinstance(featurizer, VisionTransformer):  # a CNN backbone stays in the root unit
            names.append(type(featurizer.blocks[0]).__name__)
    return sorted(set(names))


def fsdp_units(policy: nn.Module, classes: list[str] | None = None) -> dict[str, dict[str, int]]:
    """What an FSDP transformer auto-wrap by ``classes`` (default ``fsdp_unit_classes``) makes of the
    policy: {class name or "root": {"units": n, "parameters": p}}, "root" being everything outside them."""
    classes = set(classes or fsdp_unit_classes(policy))
    units: dict[str, dict[str, int]] = defaultdict(lambda: {"units": 0, "parameters": 0})
    wrapped: set[int] = set()
    for module in policy.modules():
        name = type(module).__name__
        if name in classes and id(module) not in wrapped:
            params = list(module.parameters())
            wrapped.update(id(m) for m in module.modules())
            units[name]["units"] += 1
            units[name]["parameters"] += sum(p.numel() for p in params)
    in_units = sum(u["parameters"] for u in units.values())
    units["root"] = {"units": 1, "parameters": sum(p.numel() for p in policy.parameters()) - in_units}
    return dict(units)
