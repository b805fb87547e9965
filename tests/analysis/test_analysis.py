"""Representation analysis: CAMs on real backbones, the CAM-mass and separability numbers on models and
embeddings built to give known answers, and the CLI on small data in the real formats."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from lerobot_tfd import TFDEncoder
from lerobot_tfd.analysis import (
    AnalysisFrames,
    AnalysisInputError,
    InputGeometry,
    before_after_direction,
    bootstrap_ci,
    cam_layer,
    cam_mass,
    compute_cams,
    embed_frames,
    fho_frames,
    lerobot_frames,
    separability,
    simulated_episodes,
)
from lerobot_tfd.analysis.run import AnalyzeConfig, run_analysis, scene_rows
from lerobot_tfd.encoders.base import Backbone
from lerobot_tfd.encoders.timesformer import SpaceTimeTransformer
from tests.fho_fixtures import write_fixture

REPO_ROOT = Path(__file__).resolve().parents[2]


def _images(n: int, size: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


# --------------------------------------------------------------------------------------------- CAMs
@pytest.mark.parametrize("method", ["gradcam", "gradcam++", "eigencam"])
@pytest.mark.parametrize("target", ["norm", "before_after"])
def test_resnet_cams_have_input_size_and_are_nonnegative(method, target):
    enc = TFDEncoder("r3m-resnet18", image_size=64).train()
    images = _images(5, 80)  # not 64: the encoder resizes and crops
    direction = None
    if target == "before_after":
        emb = embed_frames(enc, images)
        u, c = before_after_direction(emb, np.array([0, 0, 1, 1, 1], dtype=bool))
        # The direction is the data's; here it is the mean embedding's, so that every cell (ReLU activations,
        # all >= 0) has positive evidence and the maps cannot be empty.
        direction = (emb.mean(0) / np.linalg.norm(emb.mean(0)), c)
    cams = compute_cams(enc, images, method, target, direction, batch_size=2)
    assert cams.shape == (5, 64, 64)
    assert np.isfinite(cams).all() and (cams >= 0).all() and cams.max() <= 1.0 + 1e-6
    assert cams.reshape(5, -1).max(1).max() > 0  # some frame has a map at all
    assert enc.training  # the mode it had is restored
    assert all(p.grad is None for p in enc.parameters())  # no gradients left behind


def test_vit_and_timesformer_cams_use_patch_tokens():
    vit = TFDEncoder("mvp-vits16", image_size=32)
    layer, reshape, name = cam_layer(vit)
    assert name == "backbone.vit.blocks[-1].norm1" and layer is vit.backbone.vit.blocks[-1].norm1
    tokens = torch.randn(3, 1 + 4, 384)
    assert reshape(tokens).shape == (3, 384, 2, 2)
    cams = compute_cams(vit, _images(3, 32), "gradcam", "norm")
    assert cams.shape == (3, 32, 32) and np.isfinite(cams).all() and (cams >= 0).all()

    tsf = TFDEncoder("egovlp-timesformer", image_size=32, num_frames=2)
    tsf.backbone = SpaceTimeTransformer(embed_dim=64, depth=2, num_heads=2, img_size=32, num_frames=2)
    _, _, name = cam_layer(tsf)
    assert name == "backbone.blocks[-1].norm1"
    cams = compute_cams(tsf, _images(2, 32), "gradcam", "norm")
    assert cams.shape == (2, 32, 32) and np.isfinite(cams).all() and (cams >= 0).all()


class _Flat(Backbone):
    embed_dim = 8

    def __init__(self) -> None:
        super().__init__()
        self.proj = nn.Linear(3, 8)

    def grid_size(self, image_size: int) -> tuple[int, int]:
        return 1, 1

    def encode_frames(self, x):
        g = self.proj(x.mean(dim=(2, 3)))
        return g, g[:, None]


def test_encoder_without_spatial_map_is_refused_with_the_expected_layers():
    enc = TFDEncoder("r3m-resnet18", image_size=32)
    enc.backbone = _Flat()
    with pytest.raises(AnalysisInputError, match=r"no spatial map.*convnet\.layer4.*vit\.blocks"):
        cam_layer(enc)


# ---------------------------------------------------------------------------------- CAM mass metric
GRID = 8  # cells of the toy model's map at 64 px: 8 px each
REGION = (2, 5, 3, 6)  # rows 2..4, cols 3..5 of the grid: the marked region


class _RegionOnly(Backbone):
    """Activations exist only in the marked cells; the embedding is their mean (a ResNet-shaped toy)."""

    embed_dim = 4

    def __init__(self, constant: bool = False) -> None:
        super().__init__()
        self.constant = constant
        mask = torch.zeros(1, 1, GRID, GRID)
        r0, r1, c0, c1 = REGION
        mask[..., r0:r1, c0:c1] = 1.0
        self.register_buffer("mask", mask)
        self.convnet = nn.Module()
        self.convnet.layer4 = nn.Sequential(nn.AvgPool2d(64 // GRID), nn.Conv2d(3, 4, 1), _Gate(self))
        nn.init.constant_(self.convnet.layer4[1].weight, 0.3)
        nn.init.constant_(self.convnet.layer4[1].bias, 2.0)

    def grid_size(self, image_size: int) -> tuple[int, int]:
        return GRID, GRID

    def encode_frames(self, x):
        fmap = self.convnet.layer4(x)
        g = fmap.mean(dim=(2, 3))
        return g, fmap.flatten(2).transpose(1, 2)

    def cam_layer(self, grid):  # the R3M family's layer, as a family defines it
        return self.convnet.layer4[-1], None, "convnet.layer4[-1]"


class _Gate(nn.Module):
    def __init__(self, owner: _RegionOnly) -> None:
        super().__init__()
        self.owner = [owner]

    def forward(self, x):
        owner = self.owner[0]
        if owner.constant:  # the same activation everywhere, whatever the image
            return x * 0 + 1.0
        return torch.relu(x) * owner.mask


def _region_encoder(constant: bool) -> TFDEncoder:
    enc = TFDEncoder("r3m-resnet18", image_size=64)
    enc.backbone = _RegionOnly(constant)
    return enc


def test_cam_mass_is_high_for_a_region_model_and_at_the_floor_for_a_constant_one():
    images = _images(6, 64, seed=3)
    r0, r1, c0, c1 = REGION
    box = [(c0 * 8.0, r0 * 8.0, (c1 - c0) * 8.0, (r1 - r0) * 8.0)]  # the marked region in pixels (x, y, w, h)
    geometry = InputGeometry.of(_region_encoder(False), 64, 64)
    masks = np.stack([geometry.mask(box)] * 6)
    floor = masks.mean()
    assert floor == pytest.approx(9 / 64)

    region = compute_cams(_region_encoder(False), images, "gradcam", "norm")
    high = cam_mass(region, masks)
    assert high.min() > 0.75, high  # bilinear upsampling spills a little past the cells

    constant = compute_cams(_region_encoder(True), images, "gradcam", "norm")
    flat = cam_mass(constant, masks)
    np.testing.assert_allclose(flat, floor, atol=1e-6)


def test_cam_mass_counts_energy_inside_the_mask():
    cams = np.zeros((2, 4, 4))
    cams[0, :2, :2] = 1.0  # all inside
    cams[1] = 1.0  # uniform
    masks = np.zeros((2, 4, 4), dtype=bool)
    masks[:, :2, :2] = True
    np.testing.assert_allclose(cam_mass(cams, masks), [1.0, 0.25])
    with pytest.raises(ValueError, match="non-negative"):
        cam_mass(-cams, masks)


def test_geometry_maps_boxes_through_resize_and_centre_crop():
    enc = TFDEncoder("r3m-resnet18", image_size=112)  # R3M recipe at 112: resize 128, crop 112
    g = InputGeometry.of(enc, 224, 224)
    assert (g.sy, g.top, g.crop) == (128 / 224, 8, 112)
    x0, y0, x1, y1 = g.box_to_input((14.0, 14.0, 210.0, 210.0))  # 8 px in resized coordinates
    assert (x0, y0) == pytest.approx((0.0, 0.0)) and (x1, y1) == pytest.approx((112.0, 112.0))
    back = g.to_original(np.ones((112, 112), np.float32))
    assert back.shape == (224, 224) and back[0, 0] == 0 and back[112, 112] == pytest.approx(1.0)


# -------------------------------------------------------------------------------- separability
def test_probe_separates_constructed_embeddings_and_not_shuffled_labels():
    rng = np.random.default_rng(0)
    episodes = np.repeat(np.arange(8), 30)
    after = np.tile(np.arange(30) >= 18, 8)
    emb = rng.normal(size=(240, 16))
    emb[after, 0] += 6.0
    good = separability(emb, after, episodes, n_boot=300)
    assert good["probe_balanced_accuracy"] > 0.97
    assert good["probe_ci95"][0] > 0.9 and good["silhouette"] > 0.3
    assert good["probe_folds"] == 5 and good["episodes"] == 8

    shuffled = rng.permutation(after)
    chance = separability(emb, shuffled, episodes, n_boot=300)
    assert 0.35 < chance["probe_balanced_accuracy"] < 0.65
    assert abs(chance["silhouette"]) < 0.05


def test_probe_needs_two_episodes_and_both_kinds_of_frames():
    emb = np.random.default_rng(0).normal(size=(20, 4))
    with pytest.raises(AnalysisInputError, match="at least 2 episodes"):
        separability(emb, np.arange(20) > 10, np.zeros(20))
    with pytest.raises(AnalysisInputError, match="all before"):
        separability(emb, np.zeros(20, dtype=bool), np.repeat([0, 1], 10))


def test_bootstrap_resamples_whole_groups():
    values = np.array([0.0] * 10 + [1.0] * 10)
    groups = np.repeat([0, 1], 10)
    lo, hi = bootstrap_ci(values, groups, n_boot=500)
    assert lo == 0.0 and hi == 1.0  # only two clusters: a resample is all-0, mixed, or all-1
    lo, hi = bootstrap_ci(values, None, n_boot=500)
    assert 0.2 < lo < 0.5 < hi < 0.8


# ------------------------------------------------------------------------------------------- sources
def test_simulated_episodes_are_held_out_and_boxed():
    frames = simulated_episodes(["drawer-open-v3"], episodes_per_task=2, max_frames=30, seed=0, image_size=96)
    assert frames.num_episodes == 2 and len(frames) <= 30
    assert frames.images.shape[1:] == (96, 96, 3) and frames.images.dtype == np.uint8
    assert frames.after.any() and (~frames.after).any()
    assert all(b for b in frames.boxes), "every simulated frame has gripper / object boxes"
    assert all("analysis" in n for n in frames.episode_names)
    for e in range(2):  # after is a suffix of each episode, at its PNR
        a = frames.after[frames.episode == e]
        assert not a[0] and a[-1] and (np.diff(a.astype(int)) >= 0).all()


def test_fho_source_splits_at_the_pnr_and_names_the_missing_annotation(tmp_path):
    write_fixture(tmp_path / "fho", split="val", fmt="jpeg", n_pos=2, n_neg=1)
    frames = fho_frames(tmp_path / "fho", "val", max_frames=60)
    assert frames.num_episodes == 3  # two positive windows and the real Ego4D row; the negative is left out
    for e in range(frames.num_episodes):
        idx = frames.episode == e
        assert frames.after[idx].any() and (~frames.after[idx]).any()
    with pytest.raises(AnalysisInputError, match=r"fho_oscc-pnr_test\.json"):
        fho_frames(tmp_path / "fho", "test")


def _tiny_lerobot_dataset(root: Path, with_success: bool = True, episodes: int = 2) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.images.cam": {
            "dtype": "image",
            "shape": (32, 32, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    if with_success:
        features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("local/tiny", fps=10, root=root, features=features, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for t in range(12):
            frame = {
                "observation.images.cam": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                "observation.state": np.zeros(2, np.float32),
                "action": np.zeros(2, np.float32),
                "task": "open the drawer",
            }
            if with_success:
                frame["next.success"] = np.array([t >= 8])
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


def test_lerobot_source_splits_at_first_success_and_names_missing_keys(tmp_path):
    root = _tiny_lerobot_dataset(tmp_path / "ds")
    frames = lerobot_frames(None, root, max_frames=100)
    assert len(frames) == 24 and frames.num_episodes == 2
    np.testing.assert_array_equal(frames.after[:12], np.arange(12) >= 8)
    assert frames.images.shape == (24, 32, 32, 3)

    bare = _tiny_lerobot_dataset(tmp_path / "bare", with_success=False)
    with pytest.raises(AnalysisInputError, match=r"state_change.*next\.success.*meta/info\.json"):
        lerobot_frames(None, bare)


# ------------------------------------------------------------------------------------------------- CLI
def test_cli_writes_figures_tables_and_points(tmp_path):
    root = _tiny_lerobot_dataset(tmp_path / "ds", episodes=3)
    out = tmp_path / "analysis"
    cmd = [
        sys.executable,
        "-m",
        "lerobot_tfd.analysis.run",
        "--encoders=[r3m-resnet18, mvp-vits16]",
        "--labels=[r3m, mvp]",
        "--image_size=32",
        "--source=dataset",
        f"--dataset.root={root}",
        "--cam.scenes=2",
        "--n_boot=200",
        f"--output_dir={out}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("gradcam.png", "tsne.png", "tsne_points.csv", "metrics.json", "metrics.md"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "gradcam.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = json.loads((out / "metrics.json").read_text())
    assert set(result["encoders"]) == {"r3m", "mvp"}
    for entry in result["encoders"].values():
        assert 0.0 <= entry["separability"]["probe_balanced_accuracy"] <= 1.0
        assert entry["cam_mass"] is None  # a LeRobotDataset has no boxes
    with open(out / "tsne_points.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 36 and {r["encoder"] for r in rows} == {"r3m", "mvp"}
    assert "| r3m |" in (out / "metrics.md").read_text()
    # two backbones of other sizes on the same frames: CKA is defined, below 1, and says which sizes
    cka = result["encoders"]["mvp"]["cka_to_first"]
    assert cka["against"] == "r3m" and cka["dims"] == [512, 384] and 0 < cka["value"] < 1
    assert (
        cka["ci95"][0] <= cka["value"] <= cka["ci95"][1] and "cka_to_first" not in result["encoders"]["r3m"]
    )

    again = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT, timeout=600)
    assert again.returncode != 0 and "already holds an analysis" in again.stderr


def test_run_with_boxes_reports_cam_mass(tmp_path, monkeypatch):
    # Frames given with boxes directly, so the CAM-mass path runs end to end without a simulator.
    images = _images(16, 64, seed=1)
    frames = AnalysisFrames(
        images=images,
        episode=np.repeat([0, 1], 8),
        after=np.tile(np.arange(8) >= 4, 2),
        frame_index=np.tile(np.arange(8), 2),
        episode_names=["a", "b"],
        boxes=[[(8.0, 8.0, 24.0, 24.0)]] * 16,
        source="test frames",
    )
    cfg = AnalyzeConfig(encoders=["r3m-resnet18"], image_size=64, output_dir=str(tmp_path / "o"), n_boot=100)
    import lerobot_tfd.analysis.run as run_mod

    monkeypatch.setattr(run_mod, "load_frames", lambda _cfg: frames)
    result = run_analysis(cfg)
    mass = result["encoders"]["r3m-resnet18"]["cam_mass"]
    assert mass["frames"] == 8 and 0.0 <= mass["mean"] <= 1.0
    assert mass["floor"] == pytest.approx(576 / 4096)
    assert mass["ci95"][0] <= mass["mean"] <= mass["ci95"][1]
    assert list(scene_rows(frames, 2)) == [6, 14]  # middle of each episode's after part
    assert (tmp_path / "o" / "cam_mass_frames.csv").exists()


def test_single_episode_is_refused(tmp_path):
    root = _tiny_lerobot_dataset(tmp_path / "one", episodes=1)
    cfg = AnalyzeConfig(source="dataset", output_dir=str(tmp_path / "o"), image_size=32)
    cfg.dataset.root = str(root)
    with pytest.raises(AnalysisInputError, match="at least 2 episodes"):
        run_analysis(cfg)
