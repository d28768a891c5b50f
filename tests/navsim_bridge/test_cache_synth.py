"""End to end on the tiny synthetic world: logs read back, agent inputs, caches of navtest, human vs CV PDMS."""
import numpy as np
import pdms
import pytest

from navsim_bridge.cache import store
from navsim_bridge.cache.mapview import load_road_map
from navsim_bridge.cli import main
from navsim_bridge.paths import resolve_paths
from navsim_bridge.scenes import SceneLoader, load_split


@pytest.fixture(scope="module")
def navtest_cache(synth_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_cache")
    assert main(["cache", "--split", "navtest", "--data-root", str(synth_world), "--out", str(out), "--workers", "2",
                 "--no-progress"]) == 0
    return out


def test_splits_and_scenes_read_back(synth_world):
    paths = resolve_paths(synth_world)
    assert paths.maps_root == synth_world / "maps"
    for name in ("navtrain", "navtest"):
        split = load_split(name, synth_world)
        loader = SceneLoader.for_split(split, paths)
        assert len(loader) == len(split.scene_filter.tokens) > 0
        assert sorted(loader.get_tokens_list_per_log()) == sorted(split.scene_filter.log_names)


def test_loader_by_split_name_caps_and_refuses_empty_splits(synth_world, tmp_path):
    from navsim_bridge.scenes import SplitError

    paths = resolve_paths(synth_world)
    full = SceneLoader.for_split(load_split("navtrain", synth_world), paths)
    capped = SceneLoader.for_split_name("navtrain", paths, max_scenes=3)
    assert capped.tokens == full.tokens[:3]
    empty = tmp_path / "empty.yaml"
    empty.write_text("name: empty\ndata_split: test\nlog_names: []\n")
    with pytest.raises(SplitError, match="'empty' selects no scenes"):
        SceneLoader.for_split_name(str(empty), paths)


def test_agent_input_of_a_synthetic_scene(synth_world):
    paths = resolve_paths(synth_world)
    split = load_split("navtest", synth_world)
    loader = SceneLoader.for_split(split, paths)
    token = loader.tokens[0]
    agent_input = loader.get_agent_input(token)
    image = agent_input.cameras[-1].cam_f0.image
    assert image.shape == (90, 160, 3) and image.dtype == np.uint8 and image.std() > 1.0
    np.testing.assert_allclose(agent_input.ego_statuses[-1].ego_pose, 0.0, atol=1e-6)
    assert agent_input.ego_statuses[-1].driving_command.sum() == 1
    # the history poses lie behind the ego (it drives forward)
    assert agent_input.ego_statuses[0].ego_pose[0] <= 0.0
    future = loader.get_scene(token).get_future_trajectory(8)
    assert future.shape == (8, 3) and np.all(np.diff(future[:, 0]) >= -1e-6)


def test_centerlines_pass_junctions_on_the_route(synth_world, navtest_cache):
    scenarios = list(store.iter_cache(navtest_cache))
    maps = {}
    crossed = 0
    for s in scenarios:
        road = maps.setdefault(s["meta"]["map_name"], load_road_map(synth_world / "maps", s["meta"]["map_name"]))
        lanes = s["meta"]["centerline_lanes"]
        assert lanes[0] == s["meta"]["starting_lane"]
        for a, b in zip(lanes, lanes[1:]):
            assert b in road.lanes[a].outgoing  # a connected lane-graph path
        assert set(lanes) <= set(s["route_lane_ids"])
        crossed += any(road.lanes[i].kind == "LANE_CONNECTOR" for i in lanes)
    assert crossed > 0


def test_every_cached_scene_scores(navtest_cache):
    """Human and constant velocity score on every cache (their values are a property of the world generator
    and are reported, not pinned, here)."""
    items = pdms.load_scenarios(navtest_cache, require_candidate=True)
    assert len(items) == 6
    for item in items:
        speed = float(np.hypot(*item.scene.ego.velocity))
        const = np.column_stack([speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)])
        result = pdms.score(item.scene, np.stack([item.candidate, const]))
        assert np.all(np.isfinite(result.score)) and np.all((0 <= result.score) & (result.score <= 1))
        assert len(item.scene.reference_poses) == 51
