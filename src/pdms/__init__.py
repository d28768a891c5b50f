"""pdms — a nuplan-free, batched re-implementation of the NAVSIM v1.1 PDM score and NAVSIM v2.2's EPDMS.

    from pdms import load_scenarios, score
    scenario = load_scenarios("scenarios.jsonl.gz")[0]
    result = score(scenario.scene, candidates)   # candidates: (G, 8, 3) ego-frame poses at 0.5 s
    result.score, result.ep, result.rows()

    scenes = load_scenarios("navsim_exp/metric_cache_v2.2")   # NAVSIM's own cache folder (v1.1 or v2.2)
    results = score_epdms_batch([(s.scene, traj[s.token]) for s in scenes])   # EPDMS, EC across tokens

See docs/pdms.md for the metric definitions and the NAVSIM quirks reproduced on purpose.
"""

from .api import PDMSResult, ScoreDetails, score, score_batch, score_proposals, simulate
from .config import EPDMSConfig, PDMSConfig
from .epdms import EPDMSResult, score_epdms, score_epdms_batch
from .scene_v2 import SceneV2
from .scenario import (
    EgoState,
    MapObject,
    Observation,
    Scenario,
    ScenarioError,
    Scene,
    iter_scenarios,
    load_scenarios,
    save_scenarios,
    scene_from_dict,
    scene_to_dict,
)

__all__ = [
    "EPDMSConfig",
    "EPDMSResult",
    "EgoState",
    "MapObject",
    "Observation",
    "PDMSConfig",
    "PDMSResult",
    "Scenario",
    "ScenarioError",
    "Scene",
    "SceneV2",
    "ScoreDetails",
    "iter_scenarios",
    "load_scenarios",
    "save_scenarios",
    "scene_from_dict",
    "scene_to_dict",
    "score",
    "score_batch",
    "score_epdms",
    "score_epdms_batch",
    "score_proposals",
    "simulate",
]
