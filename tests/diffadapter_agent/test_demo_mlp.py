"""The demo's ego-status MLP stage trains with the configured Adam lr and epochs and records them."""
import json

from diffadapter_agent.demo import DemoConfig, train_mlp_stage
from world_fixtures import small_synth_world  # noqa: F401 (the shared fixture)


def test_demo_mlp_trains_with_its_lr_and_records_it(small_synth_world, tmp_path):
    assert DemoConfig().mlp_lr == 3e-4  # the measured setting (docs/mini-vlm.md, "Is the MLP trained well?")
    runs = {}
    for lr in (3e-4, 1e-3):
        cfg = DemoConfig(out=str(tmp_path), mlp_epochs=2, mlp_lr=lr, progress=False)
        runs[lr] = train_mlp_stage(cfg, small_synth_world, tmp_path / f"mlp-{lr}")
        record = json.loads((runs[lr] / "config.json").read_text())
        assert record["config"]["lr"] == lr and record["meta"]["lr"] == lr and record["meta"]["epochs"] == 2
    assert (runs[3e-4] / "model.safetensors").read_bytes() != (runs[1e-3] / "model.safetensors").read_bytes()
