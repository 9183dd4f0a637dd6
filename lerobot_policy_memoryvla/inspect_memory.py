"""See the memory: what the bank of a MemoryVLA checkpoint holds and what each model call reads from it.

    python -m lerobot_policy_memoryvla.inspect_memory --policy.path=CHECKPOINT \\
        --env.type=memory_suite --env.task=ShellGame [--n_episodes=2] [--output_dir=outputs/inspect]
    python -m lerobot_policy_memoryvla.inspect_memory --policy.path=CHECKPOINT \\
        --dataset.repo_id=REPO --dataset.root=FOLDER --dataset.episode=3

The env is any that lerobot-eval takes (``--env.*`` as there; episodes run through lerobot-eval's own
rollout, one env row); a dataset episode is replayed frame by frame through the policy, which calls the
model as at inference. Each episode gets a folder with

* ``attention.png``: cognitive and perceptual retrieval attention; rows are model calls, columns the
  timesteps of the episode's calls, each bank entry drawn over the timesteps it holds (a merged entry
  spans its parents, outlined);
* ``retrieved_frames.png``: for some calls, the current frame beside the frames of the three entries
  each stream attends to most;
* ``patch_attention.png``: for the same calls, the perceptual attention over the patch grid of the
  most-attended past frame, overlaid on it;
* ``episode.mp4``: the model's camera view at every step with the current call's attention strip below;
* ``memory.json``: the numbers behind the pictures.

Attention is averaged over the retrieval layers, heads and query tokens; an entry's weight sums its tokens'.
"""

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot import envs  # noqa: F401 (registers the env configs)
from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.lerobot_types import TransitionKey
from lerobot.utils.constants import OBS_STR
from lerobot.utils.random_utils import set_seed
from tqdm import tqdm

from .probe import STREAMS, MemoryCall, MemoryProbe, entry_spans, unwrapped

SHOWN_ENTRIES = 3  # thumbnails per stream and call
STRIP_HEIGHT = 24  # pixels per stream of the video's attention strip
VIDEO_SIZE = 256  # the camera view is upscaled to this width in the video


@dataclass
class DatasetEpisodeConfig:
    repo_id: str  # the recorded LeRobotDataset
    root: str | None = None  # its local folder (None: the hub cache)
    episode: int = 0  # the episode index to replay


@dataclass
class InspectConfig:
    """What to inspect: ``--policy.path`` and either ``--env.*`` or ``--dataset.*``."""

    env: envs.EnvConfig | None = None
    dataset: DatasetEpisodeConfig | None = None
    policy: PreTrainedConfig | None = None
    n_episodes: int = 1  # per env task (env mode)
    seed: int = 1000  # of the first episode; episode i is seeded seed + i
    output_dir: Path = Path("outputs/inspect")  # one folder per episode is written here
    shown_calls: int = 8  # calls in retrieved_frames.png and patch_attention.png
    video: bool = True  # also write episode.mp4

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path is None:
            raise ValueError("Give the checkpoint to inspect: --policy.path=<folder or hub id>.")
        cli_overrides = parser.get_cli_overrides("policy") or []
        self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=cli_overrides)
        self.policy.pretrained_path = Path(policy_path)
        if (self.env is None) == (self.dataset is None):
            raise ValueError(
                "Give either an env (--env.type=...) or a dataset episode (--dataset.repo_id=...)."
            )

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


# Episodes -------------------------------------------------------------------------------------------------


@dataclass
class Episode:
    """One inspected episode: the model's view at every step and the probe's record of every call."""

    name: str
    frames: list[torch.Tensor]  # [3, H, W] per step, what the model saw (after the preprocessor)
    call_steps: list[int]  # the step of each model call
    calls: list[MemoryCall]
    success: bool | None  # None for a dataset episode


def _last_step_hook(preprocessor, camera: str, frames: list):
    """Collects the camera image after the preprocessor's last step, at every step."""
    last = len(preprocessor.steps) - 1

    def hook(index, transition):
        if index == last:
            frames.append(transition[TransitionKey.OBSERVATION][camera][0].detach().float().cpu())

    preprocessor.register_after_step_hook(hook)
    return hook


def env_episodes(cfg: InspectConfig, policy, preprocessor, postprocessor) -> list[Episode]:
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    suites = make_env(cfg.env, n_envs=1)
    episodes = []
    frames: list = []
    hook = _last_step_hook(preprocessor, policy.config.camera_key, frames)
    try:
        for suite, tasks in suites.items():
            for task_id, env in tasks.items():
                for i in tqdm(range(cfg.n_episodes), desc=f"{suite} task {task_id}", unit="episode"):
                    frames.clear()
                    call_steps: list[int] = []
                    with MemoryProbe(policy) as probe:

                        def after_select_action(_, probe=probe, call_steps=call_steps):
                            if len(probe.calls) > len(call_steps):
                                call_steps.append(len(frames) - 1)

                        with torch.no_grad():
                            result = rollout(
                                env,
                                policy,
                                env_pre,
                                env_post,
                                preprocessor,
                                postprocessor,
                                seeds=[cfg.seed + i],
                                predicted_latents_callback=after_select_action,
                            )
                    episodes.append(
                        Episode(
                            name=f"{suite}_{task_id}_episode_{i}",
                            frames=list(frames),
                            call_steps=call_steps,
                            calls=probe.calls,
                            success=bool(result["success"].any()),
                        )
                    )
                env.close()
    finally:
        preprocessor.unregister_after_step_hook(hook)
    return episodes


def dataset_episode(cfg: InspectConfig, policy, preprocessor) -> list[Episode]:
    """Replays a recorded episode's frames through the policy (its actions are not used)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    spec = cfg.dataset
    dataset = LeRobotDataset(spec.repo_id, root=spec.root, episodes=[spec.episode])
    frames: list = []
    call_steps: list[int] = []
    hook = _last_step_hook(preprocessor, policy.config.camera_key, frames)
    policy.reset()
    try:
        with MemoryProbe(policy) as probe, torch.inference_mode():
            for index in tqdm(range(len(dataset)), desc=f"episode {spec.episode}", unit="frame"):
                item = dataset[index]
                observation = {
                    k: v[None] for k, v in item.items() if k.startswith(OBS_STR) and torch.is_tensor(v)
                }
                policy.select_action(preprocessor({**observation, "task": [item["task"]]}))
                if len(probe.calls) > len(call_steps):
                    call_steps.append(index)
    finally:
        preprocessor.unregister_after_step_hook(hook)
    return [Episode(f"episode_{spec.episode}", frames, call_steps, probe.calls, None)]


# What each call read, as numbers ---------------------------------------------------------------------------


def episode_record(episode: Episode, config, grid: tuple[int, int]) -> dict:
    """The JSON of one episode: per call, per stream, the entries it read (timestep, span, weight; for the
    perceptual stream also each patch's share of the entry's weight, on the ``grid`` of the perceptual
    tokens) and the most-attended entry."""
    calls = []
    spans = {s: entry_spans(episode.calls, s, config.memory_consolidation) for s in _streams(episode.calls)}
    for k, call in enumerate(episode.calls):
        record = {"call": k, "step": episode.call_steps[k], "timestep": float(call.timestep[0])}
        for stream in spans:
            read = getattr(call, stream)
            n = int(read.lengths[0])
            weights = read.entry_weights()[0, :n].tolist()
            entries = [
                {
                    "timestep": float(read.timesteps[0, j]),
                    "span": list(spans[stream][k][j]),
                    "weight": weights[j],
                }
                for j in range(n)
            ]
            if stream == "perceptual":  # where in each entry's frame the call looks: its patches' shares
                tokens = read.token_weights()[0, :n]  # [n, N_p]
                for entry, patches, weight in zip(entries, tokens, weights, strict=True):
                    entry["patch_weights"] = (patches / max(weight, 1e-12)).reshape(grid).tolist()
            record[stream] = {"entries": entries}
            if n:
                top = int(np.argmax(weights))
                record[stream]["most_attended"] = {"entry": top, "timestep": entries[top]["timestep"]}
        calls.append(record)
    return {
        "episode": episode.name,
        "success": episode.success,
        "steps": len(episode.frames),
        "memory_length": config.memory_length,
        "consolidation": config.memory_consolidation,
        "patch_grid": list(grid),
        "calls": calls,
    }


def _streams(calls: list[MemoryCall]) -> list[str]:
    return [s for s in STREAMS if calls and getattr(calls[0], s) is not None]


# Pictures -------------------------------------------------------------------------------------------------


def _image(tensor: torch.Tensor) -> np.ndarray:
    return tensor.permute(1, 2, 0).clamp(0, 1).numpy()  # [H, W, 3]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, title: str) -> None:
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    _pyplot().close(fig)


@dataclass(frozen=True)
class _Layout:
    """What the pictures of one episode share: its streams, the timesteps of its calls (one column each)
    and the frame each call saw, by its timestep."""

    streams: list[str]
    timesteps: list[float]
    frames: dict[float, torch.Tensor]

    @classmethod
    def of(cls, record: dict, episode: Episode):
        timesteps = sorted({c["timestep"] for c in record["calls"]})
        frames = {float(call.timestep[0]): call.images[0] for call in episode.calls}
        return cls([s for s in STREAMS if s in record["calls"][0]], timesteps, frames)

    def row(self, call: dict, stream: str) -> np.ndarray:
        """[T] the call's weight on each timestep's column (an entry covers its span); NaN: no entry."""
        column = {t: i for i, t in enumerate(self.timesteps)}
        weights = np.full(len(self.timesteps), np.nan)
        for entry in call[stream]["entries"]:
            first, last = (column[t] for t in entry["span"])
            weights[first : last + 1] = entry["weight"]
        return weights


def _shown(record: dict, count: int) -> list[int]:
    """Up to ``count`` calls that read something, spread over the episode (the first and last included)."""
    reading = [c["call"] for c in record["calls"] if any(c.get(s, {}).get("entries") for s in STREAMS)]
    if len(reading) <= count:
        return reading
    return [reading[round(i * (len(reading) - 1) / (count - 1))] for i in range(count)]


def attention_map(record: dict, layout: _Layout, path: Path) -> None:
    from matplotlib.patches import Rectangle

    plt, calls, T = _pyplot(), record["calls"], len(layout.timesteps)
    width, height = max(5.0, 1.5 + 0.28 * T), max(2.5, 1.2 + 0.22 * len(calls))
    fig, axes = plt.subplots(
        1, len(layout.streams), figsize=(width * len(layout.streams), height), squeeze=False
    )
    column = {t: i for i, t in enumerate(layout.timesteps)}
    for ax, stream in zip(axes[0], layout.streams, strict=True):
        grid = np.stack([layout.row(call, stream) for call in calls])  # [calls, T]
        image = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis", aspect="auto", interpolation="nearest")
        for r, call in enumerate(calls):
            for entry in call[stream]["entries"]:
                first, last = (column[t] for t in entry["span"])
                if last > first:  # a merged entry: outline the timesteps it holds
                    ax.add_patch(
                        Rectangle((first - 0.5, r - 0.5), last - first + 1, 1, fill=False, ec="white", lw=1)
                    )
        ax.set_title(f"{stream} stream", fontsize=10)
        ax.set_xlabel("entry timestep (model call that wrote it)")
        ax.set_ylabel("model call")
        ticks = range(0, T, max(1, T // 20))
        ax.set_xticks(ticks, [f"{layout.timesteps[i]:g}" for i in ticks])
        fig.colorbar(image, ax=ax, fraction=0.04, label="weight")
    title = (
        f"{record['episode']}: what each model call reads from the bank (L={record['memory_length']}, "
        f"{record['consolidation']}; outlined: merged entries)"
    )
    _save(fig, path, title)


def retrieved_frames(record: dict, layout: _Layout, episode: Episode, shown: list[int], path: Path) -> None:
    plt, columns = _pyplot(), 1 + SHOWN_ENTRIES * len(layout.streams)
    fig, axes = plt.subplots(len(shown), columns, figsize=(1.6 * columns, 1.8 * len(shown)), squeeze=False)
    for row, k in zip(axes, shown, strict=True):
        call = record["calls"][k]
        row[0].imshow(_image(episode.calls[k].images[0]))
        row[0].set_title(f"call {k} (t={call['timestep']:g})", fontsize=8)
        for s, stream in enumerate(layout.streams):
            entries = sorted(call[stream]["entries"], key=lambda e: -e["weight"])[:SHOWN_ENTRIES]
            for ax, entry in zip(row[1 + s * SHOWN_ENTRIES :], entries, strict=False):
                ax.imshow(_image(layout.frames[entry["timestep"]]))
                first, last = entry["span"]
                label = f"t={first:g}" if first == last else f"t={first:g}-{last:g}"
                ax.set_title(f"{stream[:3]} {label} w={entry['weight']:.2f}", fontsize=7)
        for ax in row:
            ax.axis("off")
    order = ", ".join(layout.streams)
    _save(fig, path, f"current frame | frames of the most-attended entries ({order})")


def patch_attention(record: dict, layout: _Layout, episode: Episode, shown: list[int], path: Path) -> None:
    shown = [k for k in shown if "most_attended" in record["calls"][k].get("perceptual", {})]
    if not shown:
        return
    fig, axes = _pyplot().subplots(2, len(shown), figsize=(2.0 * len(shown), 4.2), squeeze=False)
    for i, k in enumerate(shown):
        call = record["calls"][k]
        top = call["perceptual"]["entries"][call["perceptual"]["most_attended"]["entry"]]
        axes[0, i].imshow(_image(episode.calls[k].images[0]))
        axes[0, i].set_title(f"call {k} (t={call['timestep']:g})", fontsize=8)
        past, weights = _image(layout.frames[top["timestep"]]), np.asarray(top["patch_weights"])
        axes[1, i].imshow(past)
        axes[1, i].imshow(
            weights / max(weights.max(), 1e-12),
            cmap="jet",
            alpha=0.45,
            extent=(-0.5, past.shape[1] - 0.5, past.shape[0] - 0.5, -0.5),
            interpolation="nearest",
        )
        axes[1, i].set_title(f"reads t={top['timestep']:g}", fontsize=8)
    for ax in axes.flat:
        ax.axis("off")
    _save(fig, path, "current frame | perceptual attention over the most-attended past frame's patches")


def video(record: dict, layout: _Layout, episode: Episode, path: Path, fps: int) -> None:
    """The camera view of every step over the attention strip of the latest call (one band per stream,
    one cell per timestep of the episode's calls)."""
    from lerobot.datasets.video_utils import encode_video_frames
    from matplotlib import colormaps
    from PIL import Image

    calls, colours = record["calls"], colormaps["viridis"]
    with tempfile.TemporaryDirectory() as tmp:
        latest = -1
        for step, frame in enumerate(episode.frames):
            while latest + 1 < len(calls) and calls[latest + 1]["step"] <= step:
                latest += 1
            view = Image.fromarray((_image(frame) * 255).astype(np.uint8))
            view = np.asarray(view.resize((VIDEO_SIZE, VIDEO_SIZE * frame.shape[1] // frame.shape[2])))
            bands = []
            for stream in layout.streams:
                weights = (
                    layout.row(calls[latest], stream)
                    if latest >= 0
                    else np.full(len(layout.timesteps), np.nan)
                )
                cells = np.where(np.isnan(weights)[:, None], 0.15, colours(np.nan_to_num(weights))[:, :3])
                band = Image.fromarray((cells[None] * 255).astype(np.uint8))
                bands.append(np.asarray(band.resize((VIDEO_SIZE, STRIP_HEIGHT), Image.NEAREST)))
            Image.fromarray(np.concatenate([view, *bands])).save(Path(tmp) / f"frame-{step:06d}.png")
        encode_video_frames(tmp, path, fps=fps, overwrite=True)


# The command ----------------------------------------------------------------------------------------------


def inspect(cfg: InspectConfig) -> list[dict]:
    from lerobot.policies import make_policy, make_pre_post_processors

    if getattr(cfg.policy, "type", None) != "memoryvla":
        raise ValueError(
            f"{cfg.policy.pretrained_path} is a {cfg.policy.type!r} policy, not a MemoryVLA one."
        )
    if cfg.policy.memory_type == "none":
        raise ValueError(
            f"{cfg.policy.pretrained_path} was trained with memory_type='none': it has no memory bank to "
            "inspect (its working-memory tokens go straight to the action expert)."
        )
    set_seed(cfg.seed)  # the diffusion noise too, as lerobot-eval: a rerun draws the same episodes
    policy = make_policy(cfg.policy, env_cfg=cfg.env) if cfg.env else _dataset_policy(cfg)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg.policy,
        pretrained_path=cfg.policy.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}},
    )
    if cfg.env is not None:
        episodes = env_episodes(cfg, policy, preprocessor, postprocessor)
        fps = cfg.env.fps
    else:
        episodes = dataset_episode(cfg, policy, preprocessor)
        fps = int(policy.config.fps or 10)
    records = []
    for episode in episodes:
        if not episode.calls:
            raise RuntimeError(f"{episode.name}: the policy made no model call.")
        folder = Path(cfg.output_dir) / episode.name
        folder.mkdir(parents=True, exist_ok=True)
        grid = unwrapped(policy).model.cognition.vision_backbone.grid_size
        record = episode_record(episode, policy.config, grid)
        layout, shown = _Layout.of(record, episode), _shown(record, cfg.shown_calls)
        attention_map(record, layout, folder / "attention.png")
        if shown:
            retrieved_frames(record, layout, episode, shown, folder / "retrieved_frames.png")
            patch_attention(record, layout, episode, shown, folder / "patch_attention.png")
        if cfg.video:
            video(record, layout, episode, folder / "episode.mp4", fps)
        record["pictures"] = _picture_sizes(folder)
        (folder / "memory.json").write_text(json.dumps(record, indent=1))
        print(f"{episode.name}: {len(episode.calls)} calls, written to {folder}")
        records.append(record)
    return records


def _dataset_policy(cfg: InspectConfig):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies import make_policy

    return make_policy(cfg.policy, ds_meta=LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root))


def _picture_sizes(folder: Path) -> dict[str, list[int]]:
    from PIL import Image

    return {p.name: list(Image.open(p).size) for p in sorted(folder.glob("*.png"))}


@parser.wrap()
def main(cfg: InspectConfig) -> None:
    inspect(cfg)


if __name__ == "__main__":
    main()
