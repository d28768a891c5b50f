"""A small synthetic world shared by the pretraining and mini-VLM tests (imported by them; not a conftest, whose
module name would shadow tests/navsim_bridge/conftest.py for the helpers imported from it)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def small_synth_world(tmp_path_factory):
    """A 14-scene synthetic world (2 logs x 20 frames, 160x90 CAM_F0, seed 3), written once per session."""
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    root = tmp_path_factory.mktemp("small_synth_world")
    write_world(root, WorldConfig(n_scenes=14, seed=3, frames_per_log=20, frames=FrameOptions(160, 90)))
    return root
