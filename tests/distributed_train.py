"""lerobot-train, launched by `accelerate launch`, that also saves every rank's final weights.

    accelerate launch --config_file configs/accelerate/cpu_2_processes.yaml tests/distributed_train.py \
        <lerobot-train arguments>

Each rank writes ``<output_dir>/rank<i>.safetensors`` (its unwrapped policy's state dict) when the training
ends, so that a test can check that all ranks hold the same weights.
"""

import sys
from pathlib import Path

import accelerate
from lerobot.scripts.lerobot_train import main
from safetensors.torch import save_file

_end_training = accelerate.Accelerator.end_training


def end_training(self):
    output = next(a.split("=", 1)[1] for a in sys.argv if a.startswith("--output_dir="))
    policy = self.unwrap_model(self._models[0])
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    save_file(state, str(Path(output) / f"rank{self.process_index}.safetensors"))
    _end_training(self)


accelerate.Accelerator.end_training = end_training

if __name__ == "__main__":
    main()
