"""Training steps of a tiny policy under FSDP on CPU ranks, wrapped as Accelerate wraps it on GPUs.

    accelerate launch --config_file configs/accelerate/fsdp_8gpu.yaml --num_processes=2 \
        --fsdp_sync_module_states=false --fsdp_cpu_ram_efficient_loading=false \
        tests/fsdp_train.py OUTPUT VARIANTS_JSON   # {"name": {"<field>": <value>, ...}, ...}

Accelerate turns FSDP on only for GPUs. On the CPU this script does what lerobot-train and Accelerate do
there, in the same order: an Accelerator (gloo) with bf16 mixed precision (lerobot-train's mapping of
``--policy.dtype=bfloat16``), the FSDP plugin read from the launcher's environment (the config's
``fsdp_config``) with the mixed precision that Accelerate gives it, the policy built while that plugin is
the Accelerator's, then ``FullyShardedDataParallel`` with the arguments of ``Accelerator.prepare_model``.
Accelerate refuses ``sync_module_states`` on the CPU, so every rank builds the same weights from one seed.

For each variant (the policy fields it overrides), one after the other in the same launch, each rank runs two
training steps (forward, backward) on the same batch; it writes ``OUTPUT/rank<i>.json``: per variant the
losses, the mixed precision FSDP wrapped the policy with, and the dtype of every floating buffer of the LLM
during its forward.
"""

import json
import sys
from pathlib import Path

import torch
from accelerate import Accelerator
from accelerate.state import AcceleratorState
from accelerate.utils import FullyShardedDataParallelPlugin
from torch.distributed.fsdp import FullyShardedDataParallel

from helpers import make_config, make_policy, prepared, training_batch


def main(output: Path, variants: dict[str, dict]) -> None:
    accelerator = Accelerator(cpu=True, mixed_precision="bf16")
    results = {name: train(accelerator, overrides) for name, overrides in variants.items()}
    (output / f"rank{accelerator.process_index}.json").write_text(json.dumps(results))


def train(accelerator: Accelerator, overrides: dict) -> dict:
    plugin = FullyShardedDataParallelPlugin()  # from the FSDP_* variables the launcher set
    plugin.set_mixed_precision("bf16")  # as AcceleratorState does for --mixed_precision on GPUs
    AcceleratorState().fsdp_plugin = plugin
    policy = make_policy(augment_images=False, **overrides)
    plugin.set_auto_wrap_policy(policy)
    frames = policy.config.memory_burn_in + policy.config.memory_window  # loaded per sample
    batch = prepared(policy, training_batch(make_config(memory_window=frames), batch_size=2))
    model = FullyShardedDataParallel(
        policy,
        sharding_strategy=plugin.sharding_strategy,
        auto_wrap_policy=plugin.auto_wrap_policy,
        mixed_precision=plugin.mixed_precision_policy,
        backward_prefetch=plugin.backward_prefetch,
        use_orig_params=plugin.use_orig_params,
        device_id=torch.device("cpu"),
    )
    buffers = {}

    def record_buffers(module, args):
        buffers.update({n: str(b.dtype) for n, b in module.named_buffers() if b.is_floating_point()})

    policy.model.cognition.llm.register_forward_pre_hook(record_buffers)
    losses = []
    for _ in range(2):
        with accelerator.autocast():  # lerobot-train's update step
            loss, _ = model(batch)
        loss.backward()
        losses.append(float(loss))
    return {"losses": losses, "mixed_precision": str(model.mixed_precision), "llm_buffers": buffers}


if __name__ == "__main__":
    main(Path(sys.argv[1]), json.loads(sys.argv[2]))
