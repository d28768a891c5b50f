"""A DiffAdapterAgent that also writes every trajectory it returns, for the real-NAVSIM tests.

NAVSIM v1.1's ``run_pdm_score.py`` keeps only scores. ``test_navsim_real.py`` runs that script in a subprocess with
``agent._target_`` pointing here. The agent asks for the scene (``requires_scene``), so it learns each token, and
appends one JSON line per call: the token and the 8 poses as float64 values of the float32 output.
"""
from __future__ import annotations

import json
from typing import Any, Optional

from diffadapter_agent.agent import DiffAdapterAgent


class RecordingDiffAdapterAgent(DiffAdapterAgent):
    def __init__(self, record_path: str, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.requires_scene = True  # NAVSIM then passes the scene, whose metadata names the token
        self._record_path = record_path

    def compute_trajectory(self, agent_input: Any, scene: Optional[Any] = None) -> Any:
        trajectory = super().compute_trajectory(agent_input)
        token = scene.scene_metadata.initial_token
        with open(self._record_path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"token": token, "poses": trajectory.poses.astype(float).tolist()}) + "\n")
        return trajectory
