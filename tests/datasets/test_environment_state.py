"""MetaWorld's privileged simulator state recorded with the demonstrations (`lerobot-tfd-record
--environment_state=true`): what it holds, that `tfd_bc` never takes it as an input, and the state probe of
`lerobot-tfd-analyze` that reads it (refused, naming the key, on data without it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_tfd.analysis.run import AnalyzeConfig, DatasetSource, run_analysis
from lerobot_tfd.analysis.sources import AnalysisInputError
from lerobot_tfd.datasets.metaworld_record import ENV_STATE, RecordConfig, record_metaworld
from lerobot_tfd.envs import metaworld_sim as mw

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("envstate")
    made = {}
    for name, flag in (("with_state", True), ("without", False)):
        cfg = RecordConfig(
            repo_id=f"local/{name}",
            root=str(base / name),
            n_episodes=2,
            image_size=32,
            render="fast",
            seed=3,
            environment_state=flag,
        )
        made[name] = record_metaworld(cfg)
    return made


def test_the_simulator_state_is_metaworlds_whole_observation_at_each_frame(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/with_state", root=demos["with_state"])
    feature = ds.meta.features[ENV_STATE]
    assert feature["shape"] == [39] or tuple(feature["shape"]) == (39,)
    assert feature["names"] == mw.OBSERVATION_NAMES and len(mw.OBSERVATION_NAMES) == 39
    hf = ds.hf_dataset.with_format(None)
    state = np.asarray(hf[ENV_STATE], dtype=np.float32)
    agent = np.asarray(hf["observation.state"], dtype=np.float32)
    assert np.array_equal(state[:, :4], agent)  # the same instant: the hand and gripper of the frame
    assert np.ptp(state[:, 4:7], axis=0).max() > 0.01  # the drawer moved
    assert ENV_STATE not in LeRobotDataset("local/without", root=demos["without"]).meta.features
    with pytest.raises(ValueError, match="metaworld suite only"):
        RecordConfig(suite="adroit", task="pen", minari_dataset="D4RL/pen/human-v2", environment_state=True)


def test_tfd_bc_never_takes_the_simulator_state_as_an_input(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig

    ds = LeRobotDataset("local/with_state", root=demos["with_state"])
    cfg = TFDBCConfig(
        device="cpu",
        push_to_hub=False,
        encoder="r3m-resnet18",
        encoder_weights="random",
        encoder_image_size=32,
    )
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert (
        ENV_STATE not in policy.config.input_features and "observation.image" in policy.config.input_features
    )
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    frame = {k: v.unsqueeze(0) if isinstance(v, torch.Tensor) else v for k, v in ds[0].items()}
    policy.eval()
    with torch.no_grad():
        a = policy.select_action(pre(dict(frame)))
        policy.reset()
        garbage = dict(frame, **{ENV_STATE: torch.full_like(frame[ENV_STATE], 1e6)})
        b = policy.select_action(pre(garbage))
    assert torch.equal(a, b)


def test_the_state_probe_reads_it_and_is_refused_on_data_without_it(demos, tmp_path):
    def cfg(name: str, out: str) -> AnalyzeConfig:
        return AnalyzeConfig(
            encoders=["r3m-resnet18", "mvp-vits16"],
            labels=["r3m", "mvp"],
            encoder_weights={"r3m": "random", "mvp": "random"},
            image_size=32,
            analyses=["state_probe"],
            source="dataset",
            dataset=DatasetSource(root=str(demos[name]), split_key="next.success"),
            max_frames=60,
            n_boot=100,
            output_dir=str(tmp_path / out),
        )

    result = run_analysis(cfg("with_state", "a"))
    for label in ("r3m", "mvp"):
        probe = result["encoders"][label]["state_probe"]
        assert probe["targets"] == mw.PROBE_NAMES and probe["frames"] == 60
        assert probe["ci95"][0] <= probe["r2"] <= probe["ci95"][1] and probe["r2"] <= 1.0
    diff = result["encoders"]["mvp"]["state_probe"]["difference_to_first"]
    assert diff["against"] == "r3m" and diff["ci95"][0] <= diff["r2_difference"] <= diff["ci95"][1]
    with pytest.raises(
        AnalysisInputError, match="carry no simulator state: the probe reads `observation.env"
    ):
        run_analysis(cfg("without", "b"))
