"""Where does a Mikasa-Robo checkpoint lose the cue? Linear probes before and after memory.

Two places, each probed with a ridge classifier fitted on the first 2/3 of the episodes and scored on the
rest, for the right target (ShellGameTouch: the ball's slot, left / middle / right; RememberColor: the
cue's colour):

* the cue frame, encoded by the checkpoint's VLM exactly as at inference: is the answer in the cognitive
  token and in the perceptual tokens, i.e. in what the bank stores?
* the first model call once actions act (the mugs down, the cubes shown), reached by rolling the policy out
  with ``select_action`` as lerobot-eval does. The current frame no longer shows the target, so what the
  *fused* tokens hold beyond the current ones comes from what retrieval read from the bank. One caveat: when
  the cue ends inside an earlier call's action chunk, that call (which saw the cue) has already moved the
  arm, and the current frame shows where it went; compare fused with current, not with chance.
  So each score is also given over the held-out episodes split by this (``by cue length``): where the first
  call's actions are all no-ops, the arm has not moved at the choice, and only the bank can hold the answer.
  Between the bank and the fused tokens the same call's retrieval is probed step by step: each layer's
  values of the first frame's entry (the cue's, projected: what a read can carry), its cross-attention
  output (what the queries read, before the residual adds the current tokens) and the last layer's output
  (what the gate mixes in), which says at which step a stored cue is lost.

High on the cue frame and no higher after fusion than before it means the cue is stored but not retrieved.

    python -m benchmarks.mikasa.cue_probe CHECKPOINT [--task ShellGameTouch-VLA-v0] [--episodes 120]
        [--first-seed 5000]
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from benchmarks.harness import load_checkpoint, policy_batch, results_path, write_results
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene
from lerobot_policy_memoryvla.probe import STREAM_MODULES, STREAMS, MemoryProbe


def ridge_hits(x: np.ndarray, y: np.ndarray, n_train: int, penalty: float = 10.0) -> np.ndarray:
    """Whether a one-vs-rest ridge classifier on standardised features, fitted on the first ``n_train``
    rows, names each later row's class: [len(y) - n_train] bool."""
    mean, std = x[:n_train].mean(0), x[:n_train].std(0) + 1e-6
    x = (x - mean) / std
    targets = np.eye(y.max() + 1)[y[:n_train]]
    weights = np.linalg.solve(
        x[:n_train].T @ x[:n_train] + penalty * np.eye(x.shape[1]), x[:n_train].T @ targets
    )
    return (x[n_train:] @ weights).argmax(1) == y[n_train:]


def cue_length_groups(acts_from: list[int], n_action_steps: int) -> dict[str, np.ndarray]:
    """The episodes whose first call (at step 0, the cue in view) already acts, and so moves the arm before
    the choice, and those whose first call's actions are all no-ops: name -> [len(acts_from)] bool, the
    empty groups left out."""
    acts = np.array(acts_from) < n_action_steps
    groups = {"first call acts": acts, "first call all no-op": ~acts}
    return {name: group for name, group in groups.items() if group.any()}


def cue_tokens(policy, batch) -> dict[str, np.ndarray]:
    """The working-memory tokens of one frame (the VLM only, no memory step)."""
    with torch.inference_mode():
        p, c = policy.model.cognition(
            batch[policy.config.camera_key], batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        )  # [1, N_p, d_p], [1, 1, d_c]
    return {"cognitive token": c[0, 0].numpy(), "perceptual tokens": p[0].flatten().numpy()}


def choice_tokens(policy, pre, post, env, observation, instruction: str) -> tuple[dict, dict, tuple]:
    """Roll the policy out up to its first model call once actions act: that call's tokens before and
    after the memory step and, per stream with a bank, what its retrieval wrote on the way (each layer's
    value projection of the first frame's entry, i.e. what a read could carry at most, and its
    cross-attention output before its residual; the last layer's output, which the gate mixes in);
    and per stream its retrieval's weight on the first frame's entry
    (t=0, where the cue is in view), the number of entries it read, its gate's mean weight on what it
    retrieved (NaN without a gate), how evenly its queries spread over that entry's tokens
    (``StreamRead.token_spread``) and how much of it each query puts on its own place
    (``StreamRead.own_place_weight``); and that call's memory step's inputs (the banks, the current
    tokens, the timestep: ``PerceptualCognitiveMemory.forward``'s positional arguments)."""
    calls = []

    def record(module, args, output):  # the memory's forward over one inference call (one frame)
        _, p, c, *_ = args
        fused_p, fused_c, _ = output
        calls.append(
            {"p": p[:, 0], "c": c[:, 0], "fused p": fused_p[:, 0], "fused c": fused_c[:, 0], "inputs": args}
        )

    gates = {}  # stream -> the gate's mean weight on the retrieved tokens at the latest call
    read_out = {}  # feature name -> what the latest call's retrieval wrote, before the gate

    def record_gate(stream, module, args, output):
        gates[stream] = float(module.weight(*args).mean())

    def record_attention(stream, layer, module, args, output):
        x, _, values, *_ = args  # an entry has as many tokens as the queries x
        read_out[f"{stream} values of the first frame's entry, layer {layer}"] = module.v_proj(
            values[:, : x.shape[1]]
        )
        read_out[f"{stream} attention output, layer {layer}"] = module.attend(*args)

    def record_retrieved(stream, module, args, output):
        read_out[f"{stream} retrieved, before the gate"] = output

    memory = policy.model.memory
    hooks = [memory.register_forward_hook(record)]
    for stream, attribute in STREAM_MODULES.items():
        module = getattr(memory, attribute)
        if module is None:
            continue
        for layer, block in enumerate(module.retrieval_blocks, 1):
            hooks.append(block.register_forward_hook(partial(record_attention, stream, layer)))
        hooks.append(module.retrieval_blocks[-1].register_forward_hook(partial(record_retrieved, stream)))
        if module.gate is not None:
            hooks.append(module.gate.register_forward_hook(partial(record_gate, stream)))
    try:
        with MemoryProbe(policy) as probe:
            acts_from = touch_scene(env.env).acts_from
            while True:
                revealed = int(env.unwrapped.elapsed_steps[0]) >= acts_from
                n_calls = len(calls)
                batch = policy_batch([observation], [instruction], pre)
                with torch.inference_mode():
                    action = post(policy.select_action(batch)).numpy()[0]
                if revealed and len(calls) > n_calls:
                    call = calls[-1]
                    break
                observation, *_ = env.step(action)
    finally:
        for hook in hooks:
            hook.remove()
    tokens = {
        "current cognitive token": call["c"][0, 0].numpy(),
        "current perceptual tokens": call["p"][0].flatten().numpy(),
        "fused cognitive token": call["fused c"][0, 0].numpy(),
        "fused perceptual tokens": call["fused p"][0].flatten().numpy(),
        **{name: x[0].flatten().numpy() for name, x in read_out.items()},
    }
    reads = {}
    for stream in STREAMS:
        read = getattr(probe.calls[-1], stream) if probe.calls else None
        if read is not None:
            reads[stream] = (
                float(read.entry_weights()[0, 0]),
                int(read.lengths[0]),
                gates.get(stream, np.nan),
                float(read.token_spread()[0, 0]),
                float(read.own_place_weight()[0, 0]),
            )
    return tokens, reads, call["inputs"]


def probe_parser(script: str, description: str, episodes: int) -> argparse.ArgumentParser:
    """The command line of a probe of a checkpoint's rollouts (``script``: its ``__file__``): the checkpoint,
    how many episodes from which seed, the task, where the scores go."""
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--first-seed", type=int, default=5000)
    parser.add_argument("--task", default="ShellGameTouch-VLA-v0")
    parser.add_argument("--json", type=Path, default=results_path(script), help="where the scores go")
    return parser


def main() -> None:
    args = probe_parser(__file__, __doc__, episodes=120).parse_args()
    policy, pre, post = load_checkpoint(args.checkpoint)
    env = make_mikasa_env(args.task, wrist_camera=True)  # both cameras: the policy reads its image_key
    features: dict[str, dict[str, list]] = {"cue frame": {}, "first call once actions act": {}}
    target, acts_from, reads = [], [], {}
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        torch.manual_seed(0)
        observation, _ = env.reset(seed=seed)
        policy.reset()
        target.append(touch_scene(env.env).right)
        acts_from.append(touch_scene(env.env).acts_from)
        instruction = env.task_description()
        cue = cue_tokens(policy, policy_batch([observation], [instruction], pre))
        choice, read, _ = choice_tokens(policy, pre, post, env, observation, instruction)
        frames = {"cue frame": cue, "first call once actions act": choice}
        for stream, read_stats in read.items():
            reads.setdefault(stream, []).append(read_stats)
        for frame, tokens in frames.items():
            for name, x in tokens.items():
                features[frame].setdefault(name, []).append(x)
    chance = 100 / len(touch_scene(env.env).candidates)
    env.close()
    n_train = 2 * args.episodes // 3
    print(
        f"{args.checkpoint} ({policy.config.memory_type} memory) on {args.task}: {args.episodes} episodes "
        f"from seed {args.first_seed}, probes fitted on {n_train}, scored on {args.episodes - n_train} "
        f"(chance {chance:.0f}%)"
    )
    groups = cue_length_groups(acts_from[n_train:], policy.config.n_action_steps)  # of the held-out episodes
    results, by_cue_length = {}, {name: {"episodes": int(group.sum())} for name, group in groups.items()}
    for frame, tokens in features.items():
        print(f"  {frame}:")
        for name, x in tokens.items():
            hits = ridge_hits(np.stack(x).astype(np.float64), np.array(target), n_train)
            results[f"{frame}: {name}"] = score = 100 * float(hits.mean())
            split = {group_name: 100 * float(hits[group].mean()) for group_name, group in groups.items()}
            for group_name, group_score in split.items():
                by_cue_length[group_name][f"{frame}: {name}"] = group_score
            print(
                f"    {name} ({len(x[0])} features): right target {score:.0f}% ("
                + ", ".join(f"{group_name}: {group_score:.0f}%" for group_name, group_score in split.items())
                + ")"
            )
    # the retrieval at the choice, over every episode (nothing is fitted): the first frame's entry's weight
    # against a uniform read's, 1 / the entries read
    cue_entry = {}
    for stream, rows in reads.items():
        weight, entries, gate, spread, own_place = np.array(rows).T
        all_groups = {
            "all": np.ones(len(rows), bool),
            **cue_length_groups(acts_from, policy.config.n_action_steps),
        }
        cue_entry[stream] = {
            name: {
                "episodes": int(group.sum()),
                "weight": float(weight[group].mean()),
                "uniform": float((1 / entries[group]).mean()),
                "entries read": float(entries[group].mean()),
                "gate on the retrieved": float(gate[group].mean()),
                "spread over its tokens": float(spread[group].mean()),
                "weight on its own place": float(own_place[group].mean()),
            }
            for name, group in all_groups.items()
        }
        print(
            f"  {stream} retrieval at the choice, weight on the first frame's entry: "
            + ", ".join(
                f"{name} {v['weight']:.2f} (uniform {v['uniform']:.2f}, gate {v['gate on the retrieved']:.2f}, "
                f"spread over its tokens {v['spread over its tokens']:.2f}, "
                f"on its own place {v['weight on its own place']:.3f}, n={v['episodes']})"
                for name, v in cue_entry[stream].items()
            )
        )
    write_results(
        args.json,
        {
            "checkpoint": str(args.checkpoint),
            "task": args.task,
            "episodes": args.episodes,
            "accuracy": results,
            "by cue length": by_cue_length,
            "retrieval at the choice, first frame's entry": cue_entry,
        },
    )


if __name__ == "__main__":
    main()
