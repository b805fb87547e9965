"""Publishing with `--policy.push_to_hub=true` (checked at the upload call) and pulling by Hub id offline."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from huggingface_hub import CommitInfo, HfApi, ModelCard

from lerobot_tfd.compat import offline_train_flags
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from tests.hub_cache import add_to_hub_cache

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hub") / "demos"
    record_metaworld(
        RecordConfig(repo_id="local/drawer_hub", root=str(root), n_episodes=2, image_size=48, render="fast")
    )
    return root


@pytest.mark.lerobot_compat
def test_push_then_pull_offline(tmp_path, demos, monkeypatch):
    uploads: list[tuple[str, dict[str, bytes]]] = []

    class _Repo:
        def __init__(self, repo_id: str) -> None:
            self.repo_id = repo_id

    def create_repo(self, repo_id, **kwargs):
        return _Repo(repo_id)

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        files = {
            str(p.relative_to(folder_path)): p.read_bytes()
            for p in Path(folder_path).rglob("*")
            if p.is_file()
        }
        uploads.append((repo_id, files))
        return CommitInfo(
            commit_url=f"https://huggingface.co/{repo_id}/commit/{'0' * 40}",
            commit_message=kwargs.get("commit_message", ""),
            commit_description="",
            oid="0" * 40,
        )

    # The network boundary: repo creation, upload, and the Hub's model-card validation endpoint.
    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)

    from lerobot.scripts import lerobot_train

    out_dir = tmp_path / "train"
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "lerobot-train",
            "--policy.type=tfd_bc",
            "--policy.device=cpu",
            "--policy.encoder=r3m-resnet18",
            "--policy.encoder_weights=random",  # small and fast, on purpose
            "--policy.encoder_image_size=48",
            "--policy.push_to_hub=true",
            "--policy.repo_id=tfd-test/drawer_bc",
            "--dataset.repo_id=local/drawer_hub",
            f"--dataset.root={demos}",
            "--steps=4",
            "--batch_size=8",
            "--num_workers=0",
            "--save_freq=4",
            f"--output_dir={out_dir}",
            *offline_train_flags(),
        ],
    )
    lerobot_train.main()

    from lerobot_tfd.compat import LEROBOT_07

    # model, preprocessor, postprocessor (LeRobot 0.7: then the model card and train config, in a 4th commit)
    assert [repo for repo, _ in uploads] == ["tfd-test/drawer_bc"] * (4 if LEROBOT_07 else 3)
    pushed: dict[str, bytes] = {}
    for _, files in uploads:
        pushed |= files
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "README.md",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "policy_preprocessor_step_3_normalizer_processor.safetensors",
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
    } <= set(pushed)
    card = pushed["README.md"].decode()
    # the encoder, and that it is random on purpose, in the card's tags
    assert "tfd-encoder-r3m-resnet18" in card and "tfd-encoder-random-weights" in card
    assert "local/drawer_hub" in card
    if not LEROBOT_07:  # LeRobot 0.6 lets the policy write its card; 0.7 renders its own from the config
        assert "## Visual encoder" in card and "`r3m-resnet18`" in card
        assert "randomly initialised, on purpose: --policy.encoder_weights=random" in card
    assert json.loads(pushed["config.json"])["type"] == "tfd_bc"

    folder = tmp_path / "pushed"
    for name, data in pushed.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
    cache = tmp_path / "hub_cache"
    add_to_hub_cache(cache, "tfd-test/drawer_bc", folder)

    obs = {"observation.image": torch.rand(3, 48, 48), "observation.state": torch.randn(4)}
    torch.save(obs, tmp_path / "obs.pt")
    code = f"""
import torch
import lerobot_policy_tfd  # what LeRobot's CLIs import for us
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_tfd.compat import metaworld_env_config_class
cfg = PreTrainedConfig.from_pretrained("tfd-test/drawer_bc")
cfg.pretrained_path = "tfd-test/drawer_bc"
cfg.device = "cpu"
policy = make_policy(cfg, env_cfg=metaworld_env_config_class()(task="drawer-open-v3"))   # lerobot-eval's path
pre, post = make_pre_post_processors(cfg, pretrained_path="tfd-test/drawer_bc",
                                     preprocessor_overrides={{"device_processor": {{"device": "cpu"}}}})
obs = torch.load({str(tmp_path / "obs.pt")!r})
pulled = {{"action": post(policy.select_action(pre(obs))), "state": policy.state_dict()}}
torch.save(pulled, {str(tmp_path / "pulled.pt")!r})
"""
    env = dict(
        os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(cache), PYTHONPATH=str(REPO_ROOT), MUJOCO_GL="osmesa"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    pulled = torch.load(tmp_path / "pulled.pt")

    from lerobot_tfd.policies.tfd_bc.offline_eval import load_policy_and_processors

    local, pre, post = load_policy_and_processors(out_dir / "checkpoints" / "last" / "pretrained_model")
    local_state = local.state_dict()
    assert pulled["state"].keys() == local_state.keys()
    assert all(torch.equal(pulled["state"][k], local_state[k]) for k in local_state)
    torch.testing.assert_close(pulled["action"], post(local.select_action(pre(obs))), rtol=0, atol=0)
