"""DiffAdapterAgent: the NAVSIM interface on the tiny backbone (shapes, batching, training hooks, checkpoints)."""
from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from agent_checks import assert_trains_memoises_and_round_trips
from diffadapter_agent.agent import DiffAdapterAgent
from diffadapter_agent.agent.processor import decode_pixels, encode_pixels, scene_noise_seed, scene_noise_seeds
from diffadapter_agent.model.checkpoint import CheckpointError
from diffadapter_agent.model.diffusion import fit_pose_normalizer
from diffadapter_agent.agent.navsim_compat import Trajectory


def _input(speed=5.0, seed=0, command=(0, 1, 0, 0), size=(180, 320)):
    rng = np.random.default_rng(seed)
    image = (rng.random((*size, 3)) * 255).astype(np.uint8)
    statuses = [NS(ego_pose=np.array([-speed * 0.5 * (3 - i), 0.0, 0.0], np.float32),
                   ego_velocity=np.array([speed, 0.0], np.float32), ego_acceleration=np.zeros(2, np.float32),
                   driving_command=np.array(command)) for i in range(4)]
    cameras = [NS(cam_f0=NS(image=None))] * 3 + [NS(cam_f0=NS(image=image))]
    return NS(ego_statuses=statuses, cameras=cameras, lidars=[])


@pytest.fixture(scope="module")
def agent():
    torch.manual_seed(0)
    agent = DiffAdapterAgent(seed=3)
    agent.initialize()
    targets = torch.zeros(32, 8, 3)
    targets[:, :, 0] = torch.linspace(0.5, 4, 8) * torch.linspace(0, 10, 32)[:, None]
    agent.set_normalizer(fit_pose_normalizer(targets + 0.1 * torch.randn(32, 8, 3)))
    return agent


def test_interface_and_sensor_config(agent):
    assert agent.name() == "diffadapter" and agent.requires_scene is False
    config = agent.get_sensor_config()
    assert config.cam_f0 == [3] and config.cam_l0 is False and config.lidar_pc is False
    assert config.get_sensors_at_iteration(3) == ["cam_f0"] and config.get_sensors_at_iteration(0) == []  # as NAVSIM
    assert [b.get_unique_name() for b in agent.get_feature_builders()] == ["diffadapter_features"]
    target = agent.get_target_builders()[0].compute_targets(NS(get_future_trajectory=lambda n: np.ones((n, 3))))
    assert target["trajectory"].shape == (8, 3) and target["trajectory"].dtype == torch.float32


def test_trajectories_are_float32_cpu_and_independent_of_batching(agent):
    traj = agent.compute_trajectory(_input())
    assert isinstance(traj, Trajectory) and traj.poses.shape == (8, 3) and traj.poses.dtype == np.float32
    batch = agent.compute_trajectories([_input(3.0, 1), _input(), _input(9.0, 2, (1, 0, 0, 0))])
    assert batch.shape == (3, 8, 3) and batch.dtype == np.float32 and np.isfinite(batch).all()
    np.testing.assert_allclose(batch[1], traj.poses, atol=1e-4)  # same scene, same noise, any batch
    assert not np.allclose(batch[0], batch[2])


def test_features_round_trip_pixels_and_navsim_default_collate(agent):
    feats = agent.build_features(_input())
    assert feats["input_ids"].shape == (512,) and feats["position_ids"].shape == (3, 512)
    assert feats["pixel_values_u8"].dtype == torch.uint8 and feats["attention_mask"][0] == 0  # left padded
    image_processor = agent.processor.image_processor
    floats = decode_pixels(feats["pixel_values_u8"], image_processor)
    assert torch.equal(encode_pixels(floats, image_processor)["pixel_values_u8"], feats["pixel_values_u8"])
    # NAVSIM's DataLoader stacks every feature (default collate); forward must accept that layout too.
    items = [agent.build_features(_input()), agent.build_features(_input(7.0, 4))]
    stacked = torch.utils.data.default_collate(items)
    agent.eval()
    from_stack = agent.forward(stacked)["trajectory"]
    from_collate = agent.forward(agent.collate(items))["trajectory"]
    assert from_stack.shape == (2, 8, 3)
    torch.testing.assert_close(from_stack, from_collate)


def test_training_hooks(agent):
    items = [agent.build_features(_input(s, i)) for i, s in enumerate((2.0, 6.0))]
    batch = agent.collate(items)
    agent.train()
    assert agent.forward(batch) == {}
    target = {"trajectory": torch.zeros(2, 8, 3)}
    loss = agent.compute_loss(batch, target, {})
    assert loss.ndim == 0 and loss.requires_grad
    loss.backward()
    grads = [p.grad is not None for p in agent.trainable_parameters()]
    assert all(grads)
    assert all(p.grad is None for p in agent.model.backbone.parameters())
    agent.zero_grad(set_to_none=True)
    agent.eval()
    opt = agent.get_optimizers()
    assert isinstance(opt["optimizer"], torch.optim.AdamW) and opt["lr_scheduler"]["interval"] == "step"
    n_opt = sum(p.numel() for g in opt["optimizer"].param_groups for p in g["params"])
    assert n_opt == agent.model.num_trainable_parameters()


def test_checkpoint_round_trip_and_contradicting_settings(agent, tmp_path):
    path = agent.save_checkpoint(tmp_path / "ckpt", meta={"note": "test"})
    loaded = DiffAdapterAgent(checkpoint_path=str(path), seed=3)
    loaded.initialize()
    np.testing.assert_array_equal(loaded.compute_trajectories([_input()]), agent.compute_trajectories([_input()]))
    with pytest.raises(CheckpointError, match="num_late_layers"):
        DiffAdapterAgent(checkpoint_path=str(path), model={"num_late_layers": 3})
    saved, agent.normalizer = agent.normalizer, None
    try:
        with pytest.raises(ValueError, match="no pose normalisation"):
            agent.compute_trajectories([_input()])
    finally:
        agent.normalizer = saved


def test_hydra_agent_config_is_found_on_the_package_search_path():
    import inspect

    from hydra import compose, initialize_config_module
    from hydra.utils import get_class

    with initialize_config_module(config_module="diffadapter_agent.configs", version_base=None):
        cfg = compose(config_name=None, overrides=["+agent=diffadapter_agent", "agent.device=cuda"])
    assert get_class(cfg.agent._target_) is DiffAdapterAgent and cfg.agent.device == "cuda"
    params = inspect.signature(DiffAdapterAgent.__init__).parameters
    assert set(cfg.agent) - {"_target_", "_convert_"} <= set(params)


def test_ego_status_option_trains_on_the_status_features_and_round_trips(agent, tmp_path):
    feats = agent.build_features(_input(6.0, command=(1, 0, 0, 0)))
    np.testing.assert_allclose(feats["ego_status"].numpy(), [6.0, 0, 0, 0, 1, 0, 0, 0])
    torch.manual_seed(1)
    extended = DiffAdapterAgent(seed=3, model={"ego_status_input": True})
    extended.initialize()
    extended.set_normalizer(agent.normalizer)
    batch = extended.collate([extended.build_features(_input(s, i)) for i, s in enumerate((2.0, 6.0))])
    loaded = assert_trains_memoises_and_round_trips(extended, batch, extended.model.history_encoder.f_stat,
                                                    _input(), tmp_path)
    assert loaded.model.config.ego_status_input is True


def test_checkpoint_from_before_a_model_option_existed_loads_with_its_default(agent, tmp_path):
    import json

    path = agent.save_checkpoint(tmp_path / "old")
    config_file = path / "config.json"
    config = json.loads(config_file.read_text())
    assert config["config"]["model"].pop("ego_status_input") is False  # as written before the option existed
    config_file.write_text(json.dumps(config))
    fresh = DiffAdapterAgent(seed=3)
    fresh.load_weights(path)  # the agent's own default (False) must not read as a contradiction
    np.testing.assert_array_equal(fresh.compute_trajectories([_input()]), agent.compute_trajectories([_input()]))
    with pytest.raises(CheckpointError, match="ego_status_input"):
        DiffAdapterAgent(seed=3, model={"ego_status_input": True}).load_weights(path)


def test_bf16_backbone_runs_float32_heads_close_to_the_float32_agent(agent, tmp_path):
    """Issue 11: over a bf16 backbone the heads stay float32; a float32-trained checkpoint samples nearly the same."""
    from diffadapter_agent.model.checkpoint import backbone_fingerprint

    live = DiffAdapterAgent(seed=3)  # the fixture's setup, with every branch live (off the zero-initialised gates)
    live.set_normalizer(agent.normalizer)
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in live.trainable_parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=gen))
    path = live.save_checkpoint(tmp_path / "fp32")
    bf16 = DiffAdapterAgent(checkpoint_path=str(path), seed=3, backbone_dtype="bfloat16")
    bf16.initialize()
    assert bf16.model.backbone.dtype == torch.bfloat16
    assert {p.dtype for p in bf16.trainable_parameters()} == {torch.float32}
    inputs = [_input(3.0, 1), _input(), _input(9.0, 2, (1, 0, 0, 0)), _input(12.0, 5, (0, 0, 1, 0))]
    ref, got = live.compute_trajectories(inputs), bf16.compute_trajectories(inputs)
    assert np.isfinite(got).all() and np.abs(ref).max() > 10.0  # metres: the scenes drive somewhere
    # measured: <= 0.3 m in x (of ~40 m), <= 0.003 m in y, <= 0.004 rad in heading over 4 scenes
    np.testing.assert_allclose(got[..., :2], ref[..., :2], atol=0.5)
    np.testing.assert_allclose(got[..., 2], ref[..., 2], atol=0.05)
    # the backbone fingerprint ignores the dtype; checkpoints with the old (dtype-bound) fingerprint still load,
    # a checkpoint of another backbone still does not
    assert backbone_fingerprint(bf16.model.backbone) == backbone_fingerprint(live.model.backbone)
    legacy = live.save_checkpoint(tmp_path / "legacy",
                                  meta={"backbone_fingerprint": backbone_fingerprint(live.model.backbone, legacy=True)})
    DiffAdapterAgent(checkpoint_path=str(legacy), seed=3).initialize()
    other = live.save_checkpoint(tmp_path / "other", meta={"backbone_fingerprint": "0123456789abcdef"})
    with pytest.raises(CheckpointError, match="fingerprint"):
        DiffAdapterAgent(checkpoint_path=str(other), seed=3).initialize()


# ---------------------------------------------------------------------------------------------------------------
# Issue 11 section 2: the per-scene noise must not depend on the last bits of the agent input's floats.

CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")


def _bridge_input(root, seed, yaw_rate):
    """The bridge's AgentInput of a 4-frame scene at UTM coordinates (straight: the issue's ~1e-10 m offsets)."""
    from PIL import Image

    from navsim_bridge.agent_input import build_agent_input

    rng = np.random.default_rng(seed)
    x, y = 664_430.17 + rng.uniform(-500, 500), 3_997_672.58 + rng.uniform(-500, 500)
    heading, speed = rng.uniform(-np.pi, np.pi), rng.uniform(2.0, 15.0)
    frames = []
    for i in range(4):
        yaw = heading + yaw_rate * 0.5 * i
        token = f"s{seed}-{i}"
        cams = {name: {"data_path": f"log/{name}/{token}.jpg", "sensor2lidar_rotation": np.eye(3),
                       "sensor2lidar_translation": np.array([1.5, 0.0, 1.6]), "distortion": np.zeros(5),
                       "cam_intrinsic": np.array([[100.0, 0, 160], [0, 100.0, 90], [0, 0, 1]])} for name in CAMERAS}
        frames.append({"token": token, "ego2global_translation": np.array([x, y, 0.0]),
                       "ego2global_rotation": np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]),
                       "ego_dynamic_state": [speed, 0.0, rng.normal(), rng.normal()],
                       "driving_command": np.eye(4, dtype=np.int64)[seed % 4], "cams": cams})
        x, y = x + speed * 0.5 * np.cos(yaw), y + speed * 0.5 * np.sin(yaw)
    image = root / "log" / "CAM_F0" / f"s{seed}-3.jpg"
    image.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((rng.random((180, 320, 3)) * 255).astype(np.uint8)).save(image)
    return build_agent_input(frames, root)


def _one_ulp(agent_input, direction):
    """A copy with every float array of the input (poses, dynamics, camera calibration) moved by one ulp."""
    import copy

    out = copy.deepcopy(agent_input)

    def bump(obj):
        for name, value in vars(obj).items():
            if isinstance(value, np.ndarray) and value.dtype.kind == "f":
                setattr(obj, name, np.nextafter(value, np.array(direction, dtype=value.dtype)))

    for status in out.ego_statuses:
        bump(status)
    for cameras in out.cameras:
        for name in vars(cameras):
            bump(getattr(cameras, name))
    return out


def test_one_ulp_in_every_input_float_gives_the_same_trajectory(agent, tmp_path):
    """NAVSIM's runner and pdms-eval must plan the same: float noise may not pick another noise draw.

    The noise seed reads integers only, so it is equal exactly. The history encoder does read the float poses,
    so one ulp of input could move the output by float32 rounding; the bound 1e-4 m allows that (measured: 0).
    A seed over the poses' float bytes (the rule before) drew other noise here: trajectories 25-36 m apart.
    """
    inputs = [_bridge_input(tmp_path, seed, rate) for seed, rate in ((0, 0.0), (1, 0.2))]  # straight, turning
    assert abs(float(inputs[0].ego_statuses[0].ego_pose[1])) < 1e-8  # the near-zero lateral offset
    base_features = agent.collate([agent.build_features(a) for a in inputs])
    base = agent.compute_trajectories(inputs)
    for direction in (np.inf, -np.inf):
        moved = [_one_ulp(a, direction) for a in inputs]
        assert not np.array_equal(moved[0].ego_statuses[0].ego_pose, inputs[0].ego_statuses[0].ego_pose)
        features = agent.collate([agent.build_features(a) for a in moved])
        assert not torch.equal(features["history_poses"], base_features["history_poses"])  # the floats differ
        assert torch.equal(features["input_ids"], base_features["input_ids"])  # the 2-decimal prompt does not
        assert scene_noise_seeds(features, 3) == scene_noise_seeds(base_features, 3)
        np.testing.assert_allclose(agent.compute_trajectories(moved), base, rtol=0, atol=1e-4)


def test_noise_seed_reads_tokens_grid_and_pixel_codes_in_any_batch_layout(agent):
    items = [agent.build_features(_input()), agent.build_features(_input(7.0, 4))]
    seeds = scene_noise_seeds(agent.collate(items), 3)
    assert scene_noise_seeds(torch.utils.data.default_collate(items), 3) == seeds  # NAVSIM's stacked layout
    assert scene_noise_seeds(agent.collate(items[::-1]), 3) == seeds[::-1]
    assert scene_noise_seeds(agent.collate(items), 4) != seeds and seeds[0] != seeds[1]
    one = items[0]
    ids = one["input_ids"][one["attention_mask"].bool()].numpy()
    grid, codes = one["image_grid_thw"].numpy(), one["pixel_values_u8"].numpy()
    assert seeds[0] == scene_noise_seed(3, ids, grid, codes)
    changed = codes.copy()
    changed[0, 0] ^= 1  # one pixel code
    assert scene_noise_seed(3, ids, grid, changed) != seeds[0]
    assert scene_noise_seed(3, ids[:-1], grid, codes) != seeds[0]
    # fixed encodings: the same integers in another dtype or byte order give the same seed
    assert scene_noise_seed(3, ids.astype(">i8"), grid.astype(np.int32), codes) == seeds[0]
    floats = decode_pixels(one["pixel_values_u8"], agent.processor.image_processor).numpy()
    assert scene_noise_seed(3, ids, grid, floats) == scene_noise_seed(3, ids, grid, floats.astype(">f4"))
    assert 0 <= seeds[0] < 2 ** 63
