"""Can the memory's read carry ShellGameTouch's cue to the choice when it is asked to? The read, trained on
the ball's slot.

``cue_probe`` finds on the base-camera memory checkpoints that, at the choice (the first model call once
actions act), the cue frame's entry names the ball's slot (its values: 81-91% of the held-out episodes) and
the retrieval's cross-attention over it does not (28-48%, chance 33%): the action loss has not taught the
read to carry it. This asks whether the read can, with the checkpoint's banks as they are. It rolls the
checkpoint out as ``cue_probe`` does (the same episodes, from seed 5000) and keeps the memory step's inputs at
the choice: the banks, the current tokens, the timestep. Then, on the first 2/3 of the episodes, a linear
head on the perceptual tokens and another on the cognitive token learn to name the slot, reading:

* the bank's first entry, the cue frame's, as stored (what a read could carry at most),
* the current tokens (what the frame at the choice gives),
* the fused tokens of the checkpoint's read (the memory frozen: what the action loss taught),
* the fused tokens of a read trained on the slot (every weight of the PCMB trained too, from the
  checkpoint's, through the heads' loss; the VLM and the banks stay the checkpoint's),
* the same with a learned place per perceptual token added to the retrieval's queries and keys (as
  ``memory_token_positions=true`` does; zero at the start, so the checkpoint's read), which lets a query
  read the cue entry by where in the image and not only by content.

Each trains with the policy's optimizer settings (AdamW at its lr and weight decay, gradient clip) on batches
of 32 and is scored on the held-out episodes, by its heads and by ``cue_probe``'s ridge probe fitted afresh
on its tokens (the numbers compare with ``cue_probe``'s). For the reads it also gives, over the held-out
episodes, ``StreamRead``'s measures of the perceptual read on the first frame's entry (the cue's) and the
gate's share of the retrieved.

The trained read far above the current tokens: the read's form can carry the cue, the action loss is the weak
teacher. Near them: the read's form cannot, whatever the loss.

    python -m benchmarks.mikasa.read_capacity CHECKPOINT [--episodes 480] [--steps 1500] [--cache FILE]
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from benchmarks.harness import load_checkpoint, write_results
from benchmarks.mikasa.cue_probe import choice_tokens, cue_length_groups, probe_parser, ridge_hits
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene
from lerobot_policy_memoryvla.memory import MemoryState, PerceptualCognitiveMemory
from lerobot_policy_memoryvla.probe import MemoryProbe

BATCH = 32
HEADS = ("perceptual tokens", "cognitive token")


@dataclass(frozen=True)
class ChoiceSteps:
    """The memory step at the choice of E episodes, batched: its inputs and the ball's slot."""

    state: MemoryState  # the banks before the step, E rows
    p: Tensor  # [E, 1, N_p, d_p] current perceptual tokens
    c: Tensor  # [E, 1, 1, d_c] current cognitive token
    t: Tensor  # [E, 1] the step's timestep
    slots: Tensor  # [E] the ball's slot (left / middle / right)
    acts_from: Tensor  # [E] the first step at which actions act

    def rows(self, index: Tensor) -> ChoiceSteps:
        return ChoiceSteps(
            self.state.select_rows(index),
            *(x[index] for x in (self.p, self.c, self.t, self.slots, self.acts_from)),
        )

    def save(self, path: Path, origin: str) -> None:
        """To ``path``, with ``origin`` (where the steps came from: checkpoint, task, seeds)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tensors = {"p": self.p, "c": self.c, "t": self.t, "slots": self.slots, "acts_from": self.acts_from}
        torch.save({"origin": origin, "state": self.state.state_dict(), **tensors}, path)

    @classmethod
    def load(cls, path: Path, origin: str) -> ChoiceSteps:
        """The steps saved at ``path``, which must come from ``origin``."""
        saved = torch.load(path)
        found = saved.pop("origin")
        if found != origin:
            raise ValueError(f"{path} holds the memory steps of another run ({found!r}), not of {origin!r}")
        return cls(MemoryState.from_state_dict(saved.pop("state")), **saved)


def collect(policy, pre, post, task: str, first_seed: int, episodes: int) -> ChoiceSteps:
    """Each episode's memory step at the choice, the policy rolled out as lerobot-eval does."""
    env = make_mikasa_env(task, wrist_camera=True)  # both cameras: the policy reads its image_key
    states, p, c, t, slots, acts_from = [], [], [], [], [], []
    for seed in range(first_seed, first_seed + episodes):
        torch.manual_seed(0)
        observation, _ = env.reset(seed=seed)
        policy.reset()
        scene = touch_scene(env.env)
        _, _, (state, p_k, c_k, t_k, *_) = choice_tokens(
            policy, pre, post, env, observation, env.task_description()
        )
        for out, x in ((states, state.clone()), (p, p_k), (c, c_k), (t, t_k)):
            out.append(x)
        slots.append(scene.right)
        acts_from.append(scene.acts_from)
        if (seed - first_seed + 1) % 40 == 0:
            print(f"  {seed - first_seed + 1} of {episodes} episodes", flush=True)
    env.close()
    banks = [s.state_dict() for s in states]
    return ChoiceSteps(
        MemoryState.from_state_dict({k: torch.cat([b[k] for b in banks]) for k in banks[0]}),
        torch.cat(p),
        torch.cat(c),
        torch.cat(t),
        torch.tensor(slots),
        torch.tensor(acts_from),
    )


def with_token_positions(memory: PerceptualCognitiveMemory) -> PerceptualCognitiveMemory:
    """A copy of ``memory`` whose perceptual stream places its tokens (``MemoryStream.token_positions``,
    zero: it reads as ``memory`` does until trained)."""
    placed = copy.deepcopy(memory)
    stream = placed.perceptual_stream
    if stream.token_positions is None:
        stream.token_positions = nn.Parameter(torch.zeros(stream.num_tokens, stream.dim))  # [N_p, d_p]
    return placed


def head_inputs(
    source: str, memory: PerceptualCognitiveMemory | None, steps: ChoiceSteps
) -> dict[str, Tensor]:
    """What the heads read, flattened: the current tokens, the bank's first entry (the cue frame's, as stored)
    or the fused tokens of ``memory``'s step."""
    if source == "current":
        p, c = steps.p[:, 0], steps.c[:, 0]  # [E, N_p, d_p], [E, 1, d_c]
    elif source == "first entry":
        p, c = steps.state.perceptual.entries[:, 0], steps.state.cognitive.entries[:, 0]
    else:
        p, c, _ = memory(steps.state, steps.p, steps.c, steps.t)  # [E, 1, N_p, d_p], [E, 1, 1, d_c]
        p, c = p[:, 0], c[:, 0]
    return {"perceptual tokens": p.flatten(1), "cognitive token": c[:, 0]}  # [E, N_p*d_p], [E, d_c]


def train_heads(
    source: str,
    memory: PerceptualCognitiveMemory | None,
    train_memory: bool,
    steps: ChoiceSteps,
    n_train: int,
    args,
    config,
) -> list[dict]:
    """The two heads on ``source`` (``head_inputs``; and ``memory``'s weights when ``train_memory``) trained
    on the slot of the first ``n_train`` episodes; the held-out accuracy of each head every ``args.every``
    steps."""
    torch.manual_seed(0)
    sizes = {
        name: x.shape[1] for name, x in head_inputs("current", None, steps.rows(torch.arange(1))).items()
    }
    # standardised features, as the ridge probe's: the slot lies in a few faint ones among large others
    heads = nn.ModuleDict(
        {
            name: nn.Sequential(nn.BatchNorm1d(size, affine=False), nn.Linear(size, 3))
            for name, size in sizes.items()
        }
    )
    if memory is not None:
        memory.requires_grad_(train_memory)
    params = list(heads.parameters()) + (list(memory.parameters()) if train_memory else [])
    optimizer = torch.optim.AdamW(params, lr=config.optimizer_lr, weight_decay=config.optimizer_weight_decay)
    held_out = steps.rows(torch.arange(n_train, len(steps.slots)))
    generator = torch.Generator().manual_seed(0)
    curve = []
    for step in range(1, args.steps + 1):
        batch = steps.rows(torch.randint(0, n_train, (BATCH,), generator=generator))
        x = head_inputs(source, memory, batch)
        loss = sum(F.cross_entropy(heads[name](x[name]), batch.slots) for name in HEADS)
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, config.optimizer_grad_clip_norm)
        optimizer.step()
        if step % args.every == 0:
            heads.eval()
            with torch.no_grad():
                x = head_inputs(source, memory, held_out)
            curve.append(
                {
                    "step": step,
                    **{
                        name: 100 * float((heads[name](x[name]).argmax(1) == held_out.slots).float().mean())
                        for name in HEADS
                    },
                }
            )
            print(f"    step {step}: held out {curve[-1]}", flush=True)
            heads.train()
    return curve


def read_measures(memory: PerceptualCognitiveMemory, steps: ChoiceSteps) -> dict[str, float]:
    """Over the episodes of ``steps``: the perceptual read's weight on the first frame's entry, its spread over
    that entry's tokens and its weight on each query's own place (``StreamRead``), and each gate's mean share
    of the retrieved (NaN without a gate)."""
    gates: dict[str, list] = {"perceptual": [], "cognitive": []}

    def record_gate(stream, module, args, output):
        gates[stream].append(float(module.weight(*args).mean()))

    hooks = [
        s.gate.register_forward_hook(partial(record_gate, name))
        for name, s in (("perceptual", memory.perceptual_stream), ("cognitive", memory.cognitive_stream))
        if s is not None and s.gate is not None
    ]
    # the probe hooks the PCMB's forward and retrieval layers; no VLM runs here
    with (
        torch.no_grad(),
        MemoryProbe(SimpleNamespace(model=SimpleNamespace(memory=memory, cognition=nn.Identity()))) as probe,
    ):
        memory(steps.state, steps.p, steps.c, steps.t)
    for hook in hooks:
        hook.remove()
    read = probe.calls[-1].perceptual
    return {
        "perceptual: weight on the first frame's entry": float(read.entry_weights()[:, 0].mean()),
        "perceptual: spread over its tokens": float(read.token_spread()[:, 0].mean()),
        "perceptual: weight on its own place": float(read.own_place_weight()[:, 0].mean()),
        **{
            f"gate on the retrieved: {name}": float(np.mean(g)) if g else float("nan")
            for name, g in gates.items()
        },
    }


def main() -> None:
    parser = probe_parser(__file__, __doc__, episodes=480)
    parser.add_argument("--steps", type=int, default=1500, help="training steps of each pair of heads")
    parser.add_argument("--every", type=int, default=250, help="held-out accuracy every this many steps")
    parser.add_argument(
        "--cache", type=Path, default=None, help="the collected memory steps: reused if there"
    )
    args = parser.parse_args()
    policy, pre, post = load_checkpoint(args.checkpoint)
    if policy.config.memory_type != "both":
        raise ValueError(f"{args.checkpoint}: memory_type={policy.config.memory_type!r}; this needs 'both'")
    origin = (
        f"{args.checkpoint.resolve()} on {args.task}: {args.episodes} episodes from seed {args.first_seed}"
    )
    if args.cache is not None and args.cache.exists():
        steps = ChoiceSteps.load(args.cache, origin)
    else:
        print(f"rolling {args.episodes} episodes out to the choice, from seed {args.first_seed}")
        steps = collect(policy, pre, post, args.task, args.first_seed, args.episodes)
        if args.cache is not None:
            steps.save(args.cache, origin)
    n_train = 2 * args.episodes // 3
    groups = cue_length_groups(steps.acts_from[n_train:].tolist(), policy.config.n_action_steps)
    held_out = steps.rows(torch.arange(n_train, args.episodes))
    rows = {}
    for name, source, memory, train_memory in (
        ("the first frame's entry, as stored", "first entry", None, False),
        ("current tokens", "current", None, False),
        ("fused, the checkpoint's read", "fused", policy.model.memory, False),
        ("fused, the read trained on the slot", "fused", copy.deepcopy(policy.model.memory), True),
        (
            "fused, the read with token positions trained on the slot",
            "fused",
            with_token_positions(policy.model.memory),
            True,
        ),
    ):
        print(f"  {name}:")
        curve = train_heads(source, memory, train_memory, steps, n_train, args, policy.config)
        with torch.no_grad():
            x = head_inputs(source, memory, steps)
        row = {"curve": curve, "ridge probe": {}}
        for head in HEADS:
            hits = ridge_hits(x[head].double().numpy(), steps.slots.numpy(), n_train)
            row["ridge probe"][head] = {
                "all": 100 * float(hits.mean()),
                **{g: 100 * float(hits[group].mean()) for g, group in groups.items()},
            }
        if memory is not None:
            row["read"] = read_measures(memory, held_out)
        print(f"    ridge probe, held out: {row['ridge probe']}; read: {row.get('read', '-')}", flush=True)
        rows[name] = row
    print(
        f"\n{args.checkpoint} on {args.task}: {args.episodes} episodes from seed {args.first_seed}, trained on "
        f"{n_train}, scored on {args.episodes - n_train} (chance 33%)"
    )
    print(
        "| heads read | heads: perceptual / cognitive | ridge: perceptual / cognitive | own place | gate p / c |"
    )
    print("|---|---|---|---|---|")
    for name, row in rows.items():
        last, ridge, read = row["curve"][-1], row["ridge probe"], row.get("read", {})
        print(
            f"| {name} | {last['perceptual tokens']:.0f}% / {last['cognitive token']:.0f}% | "
            f"{ridge['perceptual tokens']['all']:.0f}% / {ridge['cognitive token']['all']:.0f}% | "
            f"{read.get('perceptual: weight on its own place', float('nan')):.3f} | "
            f"{read.get('gate on the retrieved: perceptual', float('nan')):.2f} / "
            f"{read.get('gate on the retrieved: cognitive', float('nan')):.2f} |"
        )
    write_results(
        args.json,
        {
            "checkpoint": str(args.checkpoint),
            "task": args.task,
            "episodes": args.episodes,
            "first_seed": args.first_seed,
            "trained on": n_train,
            "held out by cue length": {g: int(group.sum()) for g, group in groups.items()},
            "steps": args.steps,
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()
