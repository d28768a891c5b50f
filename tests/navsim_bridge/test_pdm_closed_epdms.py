"""PDM-Closed with NAVSIM v2.2's proposal scoring reproduces the references of the official v2.2 caches.

The bridge builds the scoring cache of navsim-world tokens from the OpenScene-layout logs and maps with
``CacheConfig(metric="epdms")``; its PDM-Closed trajectory must equal ``MetricCache.trajectory``
of the official v2.2 metric cache (read with pdms.navsim_cache). With the v1.1 scorer it differs, so the
comparison tells the two apart.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pdms"))
from navsim_world import GOLDEN, needs_golden  # noqa: E402

from navsim_bridge.cache.build import CacheConfig, build_scene_cache  # noqa: E402
from navsim_bridge.cache.mapview import load_road_map  # noqa: E402
from navsim_bridge.logs import load_log  # noqa: E402
from navsim_bridge.scenes import load_split, split_windows  # noqa: E402
from pdms.navsim_cache import cache_files, load_scene  # noqa: E402

pytestmark = needs_golden
LOG = "synth-0078-00000-corridor"  # corridor log whose references differ between v1.1 and v2.2 scoring


@pytest.fixture(scope="module")
def windows_and_references():
    world = GOLDEN / "world"
    split = load_split(world / "splits" / "navtest.yaml")
    refs = {token: load_scene(file).reference_poses
            for token, log, file in cache_files(GOLDEN / "v2.2" / "metric_cache") if log == LOG}
    only = dataclasses.replace(split.scene_filter, max_scenes=None, log_names=None, tokens=tuple(refs))
    windows = list(split_windows(load_log(world / "navsim_logs" / "test" / f"{LOG}.pkl"), only))
    road = load_road_map(world / "maps", windows[0].map_name)
    return windows, road, refs


def test_epdms_selection_reproduces_the_v22_references(windows_and_references):
    windows, road, refs = windows_and_references
    assert len(windows) == len(refs) >= 10
    errors, v11_errors = [], []
    for window in windows:
        for metric, out in (("epdms", errors), ("pdms", v11_errors)):
            cache = build_scene_cache(window, road, CacheConfig(metric=metric, include_red_lights=False,
                                                                include_candidate=False))
            poses = np.asarray(cache["pdm_reference"]["poses"])
            out.append(np.abs(poses - refs[window.token]).max())
    assert max(errors) < 1e-8, errors
    assert max(v11_errors) > 0.5  # the v1.1 scorer picks other proposals here


def test_unknown_metric_is_refused():
    with pytest.raises(ValueError, match="metric must be 'pdms' or 'epdms'"):
        CacheConfig(metric="v3")
