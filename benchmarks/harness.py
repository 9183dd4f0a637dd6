"""What the benchmarks share: the command line, building policies and inputs, timing with device
synchronisation, in-process rollouts of a checkpoint, and reporting (a markdown table on stdout and a JSON
file with the machine in the script's ``results/`` folder). The record -> train -> evaluate skeleton of the
memory experiments is ``benchmarks.study.Study``.

Run every benchmark from the repository root as a module: ``python -m benchmarks.<room>.<script>``."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation

from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy

os.environ.setdefault("SVT_LOG", "1")  # the AV1 encoder's banner, when a benchmark writes a video dataset
os.environ.setdefault("HF_HUB_OFFLINE", "1")
CAMERA = "observation.image"


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="autocast dtype")
    p.add_argument(
        "--json", type=Path, help="where to write the results (default: results/<script>.json beside it)"
    )
    return p


def study_parser(
    script: str, description: str, output: str, steps: int, episodes: int = 200, eval_episodes: int = 100
) -> argparse.ArgumentParser:
    """The command line every memory experiment (``study.Study``) shares: its work folder, where its
    results go (default ``results/`` beside ``script``), demonstrations, training steps, evaluation episodes."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--output", type=Path, default=Path(output), help="datasets, checkpoints, evaluations")
    p.add_argument("--results", type=Path, default=Path(script).parent / "results", help="table and results")
    p.add_argument("--episodes", type=int, default=episodes, help="expert demonstrations per task")
    p.add_argument("--steps", type=int, default=steps, help="training steps per variant")
    p.add_argument("--eval-episodes", type=int, default=eval_episodes, help="per evaluation seed")
    return p


def autocast(args) -> contextlib.AbstractContextManager:
    if args.dtype == "float32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(args.device).type, dtype=getattr(torch, args.dtype))


def config(preset: str = "tiny", device: str = "cpu", **overrides) -> MemoryVLAConfig:
    return MemoryVLAConfig.for_camera(CAMERA, preset=preset, device=device, **overrides)


def policy(preset: str = "tiny", device: str = "cpu", seed: int = 0, **overrides) -> MemoryVLAPolicy:
    torch.manual_seed(seed)
    built = MemoryVLAPolicy(config(preset, device, **overrides), load_pretrained_weights=False)
    return built.to(device).eval()


def load_checkpoint(
    path: Path, policy_class: type[MemoryVLAPolicy] = MemoryVLAPolicy
) -> tuple[MemoryVLAPolicy, object, object]:
    """A saved policy (of ``policy_class``) in eval mode with its saved pre- and postprocessor, as
    lerobot-eval loads them."""
    from lerobot.policies.factory import make_pre_post_processors

    loaded = policy_class.from_pretrained(path).eval()
    pre, post = make_pre_post_processors(loaded.config, pretrained_path=str(path))
    return loaded, pre, post


def policy_batch(observations: list[dict], tasks: list[str], pre) -> dict:
    """What lerobot-eval feeds a policy for one observation per env (nested dicts of numpy arrays, as the
    envs return them): stacked, converted by LeRobot's ``preprocess_observation``, with the task strings,
    through the policy's preprocessor ``pre``."""

    def stack(values: list):
        if isinstance(values[0], dict):
            return {key: stack([value[key] for value in values]) for key in values[0]}
        return np.stack(values)

    batch = preprocess_observation(stack(observations))
    batch["task"] = list(tasks)
    return pre(batch)


def play_episode(policy, pre, post, env, observation: dict, instruction: str) -> bool:
    """Run one env (a single LeRobot gym env, already reset) to the episode's end with ``select_action``
    as lerobot-eval calls it; returns ``info["is_success"]`` of the last step."""
    done, success = False, False
    while not done:
        with torch.inference_mode():
            action = post(policy.select_action(policy_batch([observation], [instruction], pre)))
        observation, _, terminated, truncated, info = env.step(action.numpy()[0])
        done, success = terminated or truncated, bool(info["is_success"])
    return success


def without_memory(with_memory: MemoryVLAPolicy, **overrides) -> MemoryVLAPolicy:
    """The same network and weights with memory_type=none (the memory modules left out)."""
    none = policy(with_memory.config.preset, str(with_memory.config.device), memory_type="none", **overrides)
    missing, unexpected = none.load_state_dict(with_memory.state_dict(), strict=False)
    assert not missing and all(k.startswith("model.memory.") for k in unexpected)
    return none


def observation(
    cfg: MemoryVLAConfig, rows: int, device: str, prompt_tokens: int = 24
) -> dict[str, torch.Tensor]:
    """A preprocessed observation: image in [0, 1] and a right-padded prompt."""
    length = cfg.tokenizer_max_length
    mask = torch.zeros(rows, length, dtype=torch.long, device=device)
    mask[:, :prompt_tokens] = 1
    vocab = int(cfg.llm_config["vocab_size"])
    return {
        CAMERA: torch.rand(rows, 3, cfg.image_size, cfg.image_size, device=device),
        "observation.language.tokens": torch.randint(0, vocab, (rows, length), device=device),
        "observation.language.attention_mask": mask,
    }


def sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def seconds(fn, repeats: int, device: str, warmup: int = 1) -> float:
    """Mean wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls, device synchronised."""
    for _ in range(warmup):
        fn()
    sync(device)
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync(device)
    return (time.perf_counter() - start) / repeats


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def machine(args) -> dict:
    device = (
        torch.cuda.get_device_name() if torch.device(args.device).type == "cuda" else platform.processor()
    )
    return {
        "device": args.device,
        "device_name": device or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "dtype": args.dtype,
    }


def results_path(script: str, suffix: str = ".json") -> Path:
    """``results/<script name><suffix>`` beside the benchmark ``script`` (its ``__file__``)."""
    return Path(script).parent / "results" / (Path(script).stem + suffix)


def write_results(path: Path, data: dict) -> None:
    """``data`` as JSON at ``path`` (folders made), and say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")
    print(f"wrote {path}")


def report(script: str, args, rows: list[dict], **summary) -> None:
    """Prints ``rows`` as a markdown table plus the summary, and writes both to JSON (``--json``, default
    ``results_path(script)``; ``script`` is the benchmark's ``__file__``)."""
    name = Path(script).stem
    print(f"\n{name} ({', '.join(f'{k} {v}' for k, v in machine(args).items())})")
    if rows:
        keys = list(rows[0])
        print("| " + " | ".join(keys) + " |")
        print("|" + "---|" * len(keys))
        for row in rows:
            print("| " + " | ".join(_fmt(row[k]) for k in keys) + " |")
    for key, value in summary.items():
        print(f"{key}: {_fmt(value)}")
    write_results(args.json or results_path(script), {"machine": machine(args), "rows": rows, **summary})


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
