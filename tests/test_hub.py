"""Sharing checkpoints (push_to_hub with our model card, from_pretrained of a hub id) and starting a fresh
policy from converted weights (pretrained_vlm, pretrained_action_expert)."""

import fnmatch
import json
import logging
from pathlib import Path
from types import SimpleNamespace

import huggingface_hub.constants
import pytest
import torch
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.factory import make_pre_post_processors
from synthetic import STATS, convert_cli, save_run, synthetic_checkpoint

from helpers import make_config, make_policy, noise_for, observation_batch, processors
from lerobot_policy_memoryvla import MemoryVLAPolicy
from lerobot_policy_memoryvla.checkpoints import load_starting_points

REPO = "someone/memoryvla-tiny"


class FakeHfApi:
    """Records what would be uploaded instead of talking to the hub."""

    uploads: list[dict] = []

    def __init__(self, *args, **kwargs):
        pass

    def create_repo(self, repo_id, private=None, exist_ok=False, **kwargs):
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
        files = {}
        for path in Path(folder_path).rglob("*"):
            name = path.relative_to(folder_path).as_posix()
            allowed = allow_patterns is None or any(fnmatch.fnmatch(name, p) for p in allow_patterns)
            ignored = any(fnmatch.fnmatch(name, p) for p in ignore_patterns or [])
            if path.is_file() and allowed and not ignored:
                files[name] = path.read_bytes()
        FakeHfApi.uploads.append({"repo_id": repo_id, "files": files})
        url = f"https://huggingface.co/{repo_id}"
        return SimpleNamespace(repo_url=SimpleNamespace(url=url), commit_url=url, oid="0" * 40)


@pytest.fixture
def fake_hub(monkeypatch):
    FakeHfApi.uploads = []
    monkeypatch.setattr("lerobot.policies.pretrained.HfApi", FakeHfApi)
    monkeypatch.setattr("lerobot.utils.hub.HfApi", FakeHfApi)
    return FakeHfApi


def publish(tmp_path, fake_hub, eval_info=None):
    """What lerobot-train does with --policy.push_to_hub=true: policy + card, then both processors."""
    policy = make_policy(memory_length=4, repo_id=REPO, push_to_hub=True)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/libero_spatial"),
        policy=policy.config,
        output_dir=tmp_path / "run",
        steps=123,
        batch_size=4,
    )
    if eval_info is not None:
        cfg.output_dir.mkdir(parents=True)
        (cfg.output_dir / "eval_info.json").write_text(json.dumps(eval_info))
    policy.push_model_to_hub(cfg)
    pre, post = processors(policy.config)
    pre.push_to_hub(REPO)
    post.push_to_hub(REPO)
    files = {name: data for upload in fake_hub.uploads for name, data in upload["files"].items()}
    return policy, files


def test_push_to_hub_uploads_weights_config_processors_and_our_card(tmp_path, fake_hub):
    _, files = publish(tmp_path, fake_hub)
    assert {u["repo_id"] for u in fake_hub.uploads} == {REPO}
    for name in (
        "config.json",
        "model.safetensors",
        "train_config.json",
        "README.md",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    ):
        assert name in files, sorted(files)
    card = files["README.md"].decode()
    assert card.startswith("---\n") and "library_name: lerobot" in card and "memoryvla" in card
    assert "Perceptual-Cognitive Memory Bank" in card and "shi2026memoryvla" in card  # what it is, citation
    assert (
        "| memory_length (L, entries per stream) | 4 |" in card and "| history window (frames) | 4 |" in card
    )
    assert "| consolidation | merge |" in card and "| fusion | gate |" in card
    assert "| starting weights | random initialisation |" in card
    assert "`local/libero_spatial`" in card and "| steps | 123 |" in card
    assert f"lerobot-eval --policy.path={REPO}" in card
    assert "No evaluation results" in card


def test_the_card_reports_evaluation_results_when_known(tmp_path, fake_hub):
    info = {"overall": {"pc_success": 84.0, "n_episodes": 50}, "per_task": []}
    _, files = publish(tmp_path, fake_hub, eval_info=info)
    assert "success 84.0% over 50 episodes" in files["README.md"].decode()


def test_a_pushed_checkpoint_loads_back_from_the_hub_cache(tmp_path, fake_hub, monkeypatch):
    policy, files = publish(tmp_path, fake_hub)
    # Lay the upload out as a hub snapshot in a cache folder, as a download would.
    cache = tmp_path / "cache"
    repo = cache / f"models--{REPO.replace('/', '--')}"
    commit = "1" * 40
    for name, data in files.items():
        (repo / "snapshots" / commit / name).parent.mkdir(parents=True, exist_ok=True)
        (repo / "snapshots" / commit / name).write_bytes(data)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))

    loaded = MemoryVLAPolicy.from_pretrained(REPO)
    pre, post = make_pre_post_processors(loaded.config, pretrained_path=REPO)
    raw = observation_batch(policy.config, 2)
    actions = []
    for p in (policy.eval(), loaded):
        p.reset()
        with torch.inference_mode():
            actions.append(post(p.select_action(pre(raw), noise=noise_for(p, 2, 0))))
    torch.testing.assert_close(actions[1], actions[0], rtol=0, atol=0)


# Starting points -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def converted_cogact(tmp_path_factory):
    root = tmp_path_factory.mktemp("cogact")
    save_run(root / "run", synthetic_checkpoint("CogACT (DiT-L)", seed=4), STATS)
    assert convert_cli("cogact", root / "run", root / "out") == 0
    return root / "out"


def test_a_fresh_policy_starts_from_converted_vlm_and_action_expert(converted_cogact):
    source = MemoryVLAPolicy.from_pretrained(converted_cogact).state_dict()
    config = make_config(
        chunk_size=8, pretrained_vlm=str(converted_cogact), pretrained_action_expert=str(converted_cogact)
    )
    torch.manual_seed(1)
    fresh = MemoryVLAPolicy(config, load_pretrained_weights=True).state_dict()
    loaded = [k for k in fresh if k.startswith(("model.cognition.", "model.action_expert."))]
    assert len(loaded) > 100 and any(k.startswith("model.cognition.perceptual_compression.") for k in loaded)
    for key in loaded:
        torch.testing.assert_close(fresh[key], source[key], rtol=0, atol=0, msg=key)
    # The memory is part of neither starting point: it keeps this policy's init.
    key = "model.memory.cognitive_stream.retrieval_blocks.0.q_proj.weight"
    assert not torch.equal(fresh[key], source[key])
    # The tokenizer comes with the VLM.
    pre = processors(config)[0]
    batch = pre(observation_batch(config, 1))
    reference = make_pre_post_processors(config, pretrained_path=str(converted_cogact))[0](
        observation_batch(config, 1)
    )
    assert torch.equal(batch["observation.language.tokens"], reference["observation.language.tokens"])


def test_a_starting_point_of_another_size_is_refused(converted_cogact):
    config = make_config(chunk_size=8, dit_hidden_size=32, pretrained_action_expert=str(converted_cogact))
    with pytest.raises(
        ValueError, match=r"`pretrained_action_expert` .*: model.action_expert.net.* has shape"
    ):
        MemoryVLAPolicy(config, load_pretrained_weights=True)


def test_the_paper_preset_without_a_starting_point_says_so(caplog):
    policy = make_policy()
    policy.config.preset = "paper"  # building the real 8B model is out of reach here; the check is the same
    with caplog.at_level(logging.WARNING):
        load_starting_points(policy)
    assert "not the paper's starting point" in caplog.text


def test_a_starting_point_that_does_not_exist_says_how_to_make_one(tmp_path):
    config = make_config(pretrained_vlm=str(tmp_path / "not-converted-yet"))
    with pytest.raises(
        FileNotFoundError, match=r"neither a local checkpoint folder nor a reachable hub.*convert"
    ):
        MemoryVLAPolicy(config, load_pretrained_weights=True)
