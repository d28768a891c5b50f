"""DiffAdapterAgent inside real NAVSIM (needs the NAVSIM devkit and nuplan-devkit; skipped otherwise).

All of this runs NAVSIM's own code. ``navsim_compat`` exports NAVSIM's classes, so the agent is a real NAVSIM
agent. NAVSIM's Hydra configs find the agent config this package ships. The slow test runs NAVSIM's scripts
``run_metric_caching.py`` and ``run_pdm_score.py`` with ``agent=diffadapter_agent`` on a tiny synthetic
world, and compares them with ``pdms-eval`` on the same checkpoint. ``docs/navsim-usage.md`` says which
versions this was run with.
"""
from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

pytest.importorskip("navsim.agents.abstract_agent", reason="needs the NAVSIM devkit and nuplan-devkit")
pytestmark = pytest.mark.navsim

import navsim  # noqa: E402
from hydra import compose, initialize_config_module  # noqa: E402
from hydra.core.global_hydra import GlobalHydra  # noqa: E402
from hydra.utils import instantiate  # noqa: E402
from navsim.agents.abstract_agent import AbstractAgent as NavsimAbstractAgent  # noqa: E402
from navsim.common import dataclasses as nd  # noqa: E402
from navsim.planning.training.abstract_feature_target_builder import (  # noqa: E402
    AbstractFeatureBuilder, AbstractTargetBuilder,
)

from diffadapter_agent.agent import navsim_compat  # noqa: E402
from diffadapter_agent.agent import DiffAdapterAgent  # noqa: E402
from diffadapter_agent.model.diffusion import fit_pose_normalizer  # noqa: E402
from pdms.csv_io import read_trajectories  # noqa: E402

SCRIPTS = Path(navsim.__file__).resolve().parent / "planning" / "script"
# NAVSIM v2 agents take a trajectory sampling; v2 renamed the caching key and scores navtest in one stage (EPDMS)
NAVSIM_V2 = "trajectory_sampling" in inspect.signature(NavsimAbstractAgent.__init__).parameters
CACHE_KEY = "metric_cache_path" if NAVSIM_V2 else "cache.cache_path"
SCORE_SCRIPT = "run_pdm_score_one_stage.py" if NAVSIM_V2 else "run_pdm_score.py"
NAVSIM_COMMON = "pkg://navsim.planning.script.config.common"
AGENT_CONFIGS = "pkg://diffadapter_agent.configs"
HERE = Path(__file__).resolve().parent
SRC = HERE.parents[1] / "src"


def _searchpath(*extra: str) -> str:
    return "hydra.searchpath=[" + ",".join([AGENT_CONFIGS, *extra, NAVSIM_COMMON]) + "]"


def _navsim_input(speed: float = 4.0, image_seed: int = 0) -> nd.AgentInput:
    """A NAVSIM AgentInput built from NAVSIM's own dataclasses: 4 history frames, CAM_F0 in the current one."""
    rng = np.random.default_rng(image_seed)
    statuses = [nd.EgoStatus(ego_pose=np.array([-speed * 0.5 * (3 - i), 0.0, 0.0], np.float64),
                             ego_velocity=np.array([speed, 0.0], np.float32),
                             ego_acceleration=np.zeros(2, np.float32), driving_command=np.array([0, 1, 0, 0]))
                for i in range(4)]
    empty = {name: nd.Camera() for name in ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2",
                                            "cam_b0")}
    image = (rng.random((90, 160, 3)) * 255).astype(np.uint8)
    cameras = [nd.Cameras(**empty)] * 3 + [nd.Cameras(**{**empty, "cam_f0": nd.Camera(image=image)})]
    return nd.AgentInput(ego_statuses=statuses, cameras=cameras, lidars=[nd.Lidar()] * 4)


def _linear_normalizer():
    torch.manual_seed(0)
    targets = torch.zeros(32, 8, 3)
    targets[:, :, 0] = torch.linspace(0.5, 4, 8) * torch.linspace(0, 10, 32)[:, None]
    return fit_pose_normalizer(targets + 0.1 * torch.randn(32, 8, 3))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A randomly initialised tiny agent saved with a fixed seed (the comparisons need no training)."""
    torch.manual_seed(0)
    agent = DiffAdapterAgent(seed=5)
    agent.set_normalizer(_linear_normalizer())
    return agent.save_checkpoint(tmp_path_factory.mktemp("navsim-real") / "ckpt")


def _compose(config_module: str, config_name: str, overrides: list[str]):
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=config_module, version_base=None):
            return compose(config_name=config_name, overrides=overrides)
    finally:
        GlobalHydra.instance().clear()


# ---------------------------------------------------------------------------------------------------------------


def test_compat_exports_navsims_own_classes():
    assert navsim_compat.NAVSIM_AVAILABLE
    assert navsim_compat.AbstractAgent is NavsimAbstractAgent
    assert navsim_compat.AbstractFeatureBuilder is AbstractFeatureBuilder
    assert navsim_compat.AbstractTargetBuilder is AbstractTargetBuilder
    assert navsim_compat.SensorConfig is nd.SensorConfig and navsim_compat.Trajectory is nd.Trajectory
    sampling = navsim_compat.make_trajectory_sampling()
    assert (sampling.num_poses, sampling.interval_length, sampling.time_horizon) == (8, 0.5, 4.0)
    trajectory = navsim_compat.make_trajectory(np.arange(24, dtype=np.float64).reshape(8, 3))
    assert isinstance(trajectory, nd.Trajectory) and trajectory.poses.dtype == np.float32
    assert trajectory.trajectory_sampling.num_poses == 8 and trajectory.trajectory_sampling.interval_length == 0.5


def test_agent_is_a_navsim_agent_on_navsims_agent_input(checkpoint):
    agent = DiffAdapterAgent(checkpoint_path=str(checkpoint))
    assert isinstance(agent, NavsimAbstractAgent) and agent.requires_scene is False
    assert all(isinstance(b, AbstractFeatureBuilder) for b in agent.get_feature_builders())
    assert all(isinstance(b, AbstractTargetBuilder) for b in agent.get_target_builders())
    sensors = agent.get_sensor_config()
    assert isinstance(sensors, nd.SensorConfig)
    assert sensors.get_sensors_at_iteration(3) == ["cam_f0"] and sensors.get_sensors_at_iteration(2) == []
    agent.initialize()
    agent_input = _navsim_input()
    trajectory = agent.compute_trajectory(agent_input)
    assert isinstance(trajectory, nd.Trajectory)
    assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32
    assert np.isfinite(trajectory.poses).all()
    # NAVSIM's own default call path (feature builders, batch dimension, forward) gives the same poses
    # (NAVSIM's base class returns the float64 it gets, this agent float32 as NAVSIM's own agents).
    base = NavsimAbstractAgent.compute_trajectory(agent, agent_input)
    np.testing.assert_array_equal(np.asarray(base.poses).astype(np.float32), trajectory.poses)  # it keeps float64
    assert not np.allclose(agent.compute_trajectory(_navsim_input(speed=9.0, image_seed=1)).poses, trajectory.poses)


def test_navsims_hydra_config_finds_and_instantiates_the_shipped_agent_config(checkpoint):
    # (navmini: NAVSIM's navtest / navtrain scene filters take minutes to parse)
    overrides = [_searchpath(), "agent=diffadapter_agent", f"agent.checkpoint_path={checkpoint}", "agent.seed=7",
                 "train_test_split=navmini", "experiment_name=x"]
    cfg = _compose("navsim.planning.script.config.pdm_scoring", "default_run_pdm_score", overrides)
    assert cfg.agent._target_ == "diffadapter_agent.agent.DiffAdapterAgent"
    # every key of the shipped config is a constructor argument
    params = inspect.signature(DiffAdapterAgent.__init__).parameters
    assert set(cfg.agent) - {"_target_", "_convert_"} <= set(params)
    agent = instantiate(cfg.agent)
    assert isinstance(agent, DiffAdapterAgent) and isinstance(agent, NavsimAbstractAgent)
    assert agent._seed == 7 and agent._checkpoint_path == str(checkpoint)
    # the training entry point finds it too
    cfg = _compose("navsim.planning.script.config.training", "default_training",
                   [_searchpath(), "agent=diffadapter_agent", "train_test_split=navmini", "experiment_name=x"])
    assert cfg.agent._target_ == "diffadapter_agent.agent.DiffAdapterAgent"


# ---------------------------------------------------------------------------------------------------------------
# NAVSIM's scripts on a tiny synthetic world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A two-log synthetic world with CAM_F0 images (navtest: one log, 5 scenes), written in this environment."""
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    root = tmp_path_factory.mktemp("navsim-real-world")
    write_world(root, WorldConfig(n_scenes=10, frames_per_log=18, seed=0, frames=FrameOptions(160, 90)))
    return root


def _navsim_split_config(world: Path, out: Path) -> Path:
    """NAVSIM's train_test_split config for the world's navtest split (a folder to add to Hydra's search path)."""
    split = yaml.safe_load((world / "splits" / "navtest.yaml").read_text())
    scene_filter = {k: split[k] for k in ("num_history_frames", "num_future_frames", "frame_interval", "has_route",
                                          "max_scenes", "log_names", "tokens")}
    config = {"data_split": split["data_split"],
              "scene_filter": {"_target_": "navsim.common.dataclasses.SceneFilter", "_convert_": "all",
                               **scene_filter}}
    folder = out / "hydra-configs"
    (folder / "train_test_split").mkdir(parents=True)
    (folder / "train_test_split" / "synth_navtest.yaml").write_text(yaml.safe_dump(config))
    return folder


def _run_script(name: str, overrides: list[str], env: dict) -> None:
    proc = subprocess.run([sys.executable, str(SCRIPTS / name), *overrides], env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"


@pytest.mark.slow
def test_run_pdm_score_with_diffadapter_agent_equals_pdms_eval(world, checkpoint, tmp_path):
    from navsim_bridge.evaluate_cli import main as pdms_eval

    exp = tmp_path / "exp"
    configs = _navsim_split_config(world, tmp_path)
    env = {**os.environ, "OPENSCENE_DATA_ROOT": str(world), "NUPLAN_MAPS_ROOT": str(world / "maps"),
           "NUPLAN_MAP_VERSION": "nuplan-maps-v1.0", "NAVSIM_EXP_ROOT": str(exp),
           "PYTHONPATH": os.pathsep.join([str(HERE), str(SRC), os.environ.get("PYTHONPATH", "")])}
    common = [_searchpath(f"file://{configs}"), "train_test_split=synth_navtest", "worker=sequential"]
    navsim_cache = exp / "navsim_metric_cache"
    _run_script("run_metric_caching.py", [*common, f"{CACHE_KEY}={navsim_cache}"], env)
    record = tmp_path / "navsim_trajectories.jsonl"
    _run_script(SCORE_SCRIPT, [*common, "agent=diffadapter_agent",
                                     "agent._target_=navsim_recorder.RecordingDiffAdapterAgent",
                                     f"+agent.record_path={record}", f"agent.checkpoint_path={checkpoint}",
                                     f"metric_cache_path={navsim_cache}", "experiment_name=navsim_run"], env)
    (navsim_csv,) = (exp / "navsim_run").glob("*/*.csv")
    navsim_rows = pd.read_csv(navsim_csv, index_col=0).iloc[:-1].set_index("token")
    navsim_trajs = {r["token"]: np.array(r["poses"]) for r in map(json.loads, record.read_text().splitlines())}

    ours = tmp_path / "pdms_eval"
    assert pdms_eval(["--split", "navtest", "--agent", "diffadapter", "--checkpoint", str(checkpoint),
                      "--data-root", str(world), "--exp-root", str(exp), "--out", str(ours), "--batch-size", "1",
                      "--no-progress"]) == 0
    our_rows = pd.read_csv(ours / "scores.csv", index_col=0).iloc[:-1].set_index("token")
    our_trajs = read_trajectories(ours / "trajectories.csv").trajectories  # exact repr floats

    tokens = yaml.safe_load((world / "splits" / "navtest.yaml").read_text())["tokens"]
    assert len(tokens) == 5
    assert sorted(navsim_rows.index) == sorted(our_rows.index) == sorted(navsim_trajs) == sorted(tokens)
    assert navsim_rows["valid"].all() and our_rows["valid"].all()
    for token in tokens:  # bit for bit: same AgentInput, same noise seed, same model
        np.testing.assert_array_equal(navsim_trajs[token], our_trajs[token], err_msg=f"trajectory of {token}")
    if NAVSIM_V2:
        return  # v2 scores EPDMS; pdms-eval the v1.1 PDMS
    columns = [c for c in navsim_rows.columns if c != "valid"]
    np.testing.assert_allclose(our_rows.loc[navsim_rows.index, columns].to_numpy(float),
                               navsim_rows[columns].to_numpy(float), rtol=0, atol=1e-6)
