"""Bad input for `diffadapter-train`, `diffadapter-rft`, `diffadapter-demo` and the agents' checkpoints and devices.

One test per case: a one-line `<prog>: error: ...` naming the problem, a non-zero exit, no traceback. Every
command runs in-process through `main([...])` and fails before any data is read or any model is trained,
except where the case is about data (feature caches), which uses a data root of a few files.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from diffadapter_agent.agent.baselines import EgoStatusMLPAgent  # noqa: E402
from diffadapter_agent.demo import main as demo_main  # noqa: E402
from diffadapter_agent.training.distributed import check_device  # noqa: E402
from diffadapter_agent.training.rft_cli import main as rft_main  # noqa: E402
from diffadapter_agent.training.sft_cli import main as train_main  # noqa: E402


def _error(capsys, main, prog: str, args) -> str:
    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:  # argparse
        code = exc.code
    _, err = capsys.readouterr()
    assert code not in (0, None)
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert lines and lines[-1].startswith(f"{prog}: error: "), err
    return lines[-1]


def train(capsys, *args) -> str:
    return _error(capsys, train_main, "diffadapter-train", [*args, "--no-progress"])


def rft(capsys, *args) -> str:
    return _error(capsys, rft_main, "diffadapter-rft", [*args, "--no-progress"])


def demo(capsys, *args) -> str:
    return _error(capsys, demo_main, "diffadapter-demo", [*args, "--no-progress"])


@pytest.fixture(scope="module")
def mlp_checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("mlp") / "ckpt"
    EgoStatusMLPAgent(hidden_layer_dim=16).save(str(path))
    return path


@pytest.fixture
def damaged(mlp_checkpoint, tmp_path):
    """A copy of the checkpoint to damage."""
    path = tmp_path / "damaged"
    shutil.copytree(mlp_checkpoint, path)
    return path


@pytest.fixture
def data_root(tmp_path) -> Path:
    """A data root with split files and an empty log folder: enough for the checks that come before data."""
    root = tmp_path / "data"
    (root / "splits").mkdir(parents=True)
    (root / "navsim_logs" / "trainval").mkdir(parents=True)
    (root / "splits" / "navtrain.yaml").write_text("data_split: trainval\n")
    return root


# ------------------------------------------------------------------------------------------------ devices


@pytest.mark.parametrize("name, expected", [
    ("bogus", "unknown device 'bogus'"),
    ("tpu", "unknown device 'tpu'"),
    ("cuda:99", "'cuda:99'"),
], ids=["bogus", "unknown-type", "gpu-index"])
def test_check_device_names_the_problem(name, expected):
    with pytest.raises(ValueError, match=expected.replace("(", r"\(")):
        check_device(name)


def test_check_device_cuda_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="CUDA is not available"):
        check_device("cuda")


def test_agent_with_a_bogus_device():
    with pytest.raises(ValueError, match="unknown device 'bogus'"):
        EgoStatusMLPAgent(device="bogus")


# ------------------------------------------------------------------------------------------------ diffadapter-train


def test_train_unknown_model_field(capsys, tmp_path):
    line = train(capsys, "--model-arg", "nosuch_field=1", "--out", tmp_path / "run")
    assert "--model-arg: unknown DiffAdapterConfig field(s): ['nosuch_field']" in line
    assert not (tmp_path / "run").exists()  # failed before anything was written


def test_train_model_arg_without_equals(capsys, tmp_path):
    line = train(capsys, "--model-arg", "adapter_dim", "--out", tmp_path / "run")
    assert "--model-arg must look like KEY=VALUE" in line


def test_train_missing_data_root(capsys, tmp_path):
    line = train(capsys, "--data-root", tmp_path / "nope", "--out", tmp_path / "run", "--device", "cpu")
    assert f"data root {tmp_path / 'nope'} does not exist" in line and "unknown split" not in line


def test_train_unknown_split(capsys, data_root, tmp_path):
    line = train(capsys, "--data-root", data_root, "--split", "nosuch", "--out", tmp_path / "run", "--device", "cpu")
    assert "unknown split 'nosuch'" in line


def test_train_bogus_device(capsys, data_root, tmp_path):
    line = train(capsys, "--data-root", data_root, "--out", tmp_path / "run", "--device", "bogus")
    assert "unknown device 'bogus'" in line


def test_train_cuda_without_cuda(capsys, data_root, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    line = train(capsys, "--data-root", data_root, "--out", tmp_path / "run", "--device", "cuda")
    assert "CUDA is not available" in line


def test_train_init_checkpoint_of_another_kind(capsys, data_root, mlp_checkpoint, tmp_path):
    line = train(capsys, "--data-root", data_root, "--out", tmp_path / "run", "--device", "cpu",
                 "--init-checkpoint", mlp_checkpoint)
    assert "holds a 'ego_status_mlp' checkpoint, expected 'diffadapter'" in line


def test_train_missing_init_checkpoint(capsys, data_root, tmp_path):
    line = train(capsys, "--data-root", data_root, "--out", tmp_path / "run", "--device", "cpu",
                 "--init-checkpoint", tmp_path / "nope")
    assert "checkpoint not found" in line


@pytest.mark.parametrize("text, expected", [("{", "is corrupt"), ("[1, 2]", "must hold a JSON object")],
                         ids=["not-json", "not-an-object"])
def test_train_corrupt_feature_cache_info(capsys, data_root, tmp_path, text, expected):
    from diffadapter_agent.agent.feature_cache import INFO_FILE

    cache = tmp_path / "features"
    cache.mkdir()
    (cache / INFO_FILE).write_text(text)
    line = train(capsys, "--data-root", data_root, "--out", tmp_path / "run", "--device", "cpu",
                 "--feature-cache", cache)
    assert f"{cache / INFO_FILE} {expected}" in line


def test_train_split_without_scenes(capsys, data_root, tmp_path):
    line = train(capsys, "--data-root", data_root, "--out", tmp_path / "run", "--device", "cpu")
    assert "gave no training scenes" in line


def test_train_write_normalization_missing_data_root(capsys, tmp_path):
    line = train(capsys, "--data-root", tmp_path / "nope", "--write-normalization", tmp_path / "n.json")
    assert "data root" in line and "does not exist" in line


# ------------------------------------------------------------------------------------------------ diffadapter-rft


def test_rft_missing_sft_checkpoint(capsys, tmp_path):
    line = rft(capsys, "--sft-checkpoint", tmp_path / "nope", "--out", tmp_path / "rft", "--device", "cpu")
    assert "checkpoint not found" in line


def test_rft_sft_checkpoint_of_another_kind(capsys, mlp_checkpoint, tmp_path):
    line = rft(capsys, "--sft-checkpoint", mlp_checkpoint, "--out", tmp_path / "rft", "--device", "cpu")
    assert "holds a 'ego_status_mlp' checkpoint, expected 'diffadapter'" in line


@pytest.mark.parametrize("weights, expected", [
    ("inf,5,2", "reward weights must be finite numbers"),
    ("nan,5,2", "reward weights must be finite numbers"),
    ("5,5", "must be three numbers"),
    ("a,b,c", "must be numbers"),
    ("-1,5,2", "must be >= 0"),
], ids=["inf", "nan", "two", "words", "negative"])
def test_rft_bad_reward_weights(capsys, tmp_path, weights, expected):
    line = rft(capsys, "--sft-checkpoint", tmp_path, f"--reward-weights={weights}", "--out", tmp_path / "rft")
    assert expected in line


def test_rft_bogus_device(capsys, tmp_path, mlp_checkpoint):
    line = rft(capsys, "--sft-checkpoint", mlp_checkpoint, "--out", tmp_path / "rft", "--device", "bogus")
    assert "unknown device 'bogus'" in line


def test_rft_zero_max_scenes(capsys, tmp_path):
    line = rft(capsys, "--sft-checkpoint", tmp_path, "--max-scenes", "0", "--out", tmp_path / "rft")
    assert "--max-scenes must be >= 1" in line


def test_rft_no_resume_over_an_existing_run(capsys, tmp_path):
    (tmp_path / "rft" / "checkpoints").mkdir(parents=True)
    (tmp_path / "rft" / "checkpoints" / "LATEST").write_text("step_1\n")
    line = rft(capsys, "--sft-checkpoint", tmp_path, "--out", tmp_path / "rft", "--no-resume")
    assert "already holds an RFT run" in line


# ------------------------------------------------------------------------------------------------ diffadapter-demo


@pytest.mark.parametrize("flag, value, expected", [
    ("--scenes", "0", "--scenes must be >= 1"),
    ("--train-steps", "0", "--train-steps must be >= 1"),
    ("--batch-size", "0", "--batch-size must be >= 1"),
    ("--workers", "0", "--workers must be >= 1"),
    ("--plots", "-1", "--plots must be >= 0"),
    ("--lr", "nan", "--lr must be a positive number"),
])
def test_demo_bad_numbers_fail_before_any_work(capsys, tmp_path, flag, value, expected):
    line = demo(capsys, "--out", tmp_path / "demo", flag, value)
    assert expected in line and not (tmp_path / "demo").exists()


@pytest.mark.parametrize("args, expected", [
    (("--no-rft", "--rft-steps", "5"), "--rft-epochs and --rft-steps set DiffGRPO, which --no-rft turns off"),
    (("--no-rft", "--rft-epochs", "2"), "--rft-epochs and --rft-steps set DiffGRPO, which --no-rft turns off"),
    (("--rft-steps", "0"), "--rft-steps must be >= 1"),
    (("--rft-epochs", "0"), "--rft-epochs must be >= 1"),
])
def test_demo_bad_rft_options_fail_before_any_work(capsys, tmp_path, args, expected):
    line = demo(capsys, "--out", tmp_path / "demo", *args)
    assert expected in line and not (tmp_path / "demo").exists()


def test_demo_out_is_a_file(capsys, tmp_path):
    (tmp_path / "demo").write_text("x")
    line = demo(capsys, "--out", tmp_path / "demo")
    assert "exists and is not a directory" in line


def test_demo_corrupt_world_manifest(capsys, tmp_path):
    (tmp_path / "demo" / "data").mkdir(parents=True)
    (tmp_path / "demo" / "data" / "world.json").write_text("{")
    line = demo(capsys, "--out", tmp_path / "demo")
    assert "diffadapter-demo: error:" in line


# ------------------------------------------------------------------------------------------------ checkpoints


def test_checkpoint_with_corrupt_config(damaged):
    config = next(p for p in damaged.iterdir() if p.suffix == ".json")
    config.write_text("{not json")
    with pytest.raises(ValueError, match="is not valid JSON"):
        EgoStatusMLPAgent(hidden_layer_dim=16, checkpoint_path=str(damaged)).initialize()


def test_checkpoint_without_weights_file(damaged):
    (damaged / "model.safetensors").unlink()
    with pytest.raises(ValueError, match="has no model.safetensors"):
        EgoStatusMLPAgent(hidden_layer_dim=16, checkpoint_path=str(damaged)).initialize()


def test_checkpoint_of_another_width(mlp_checkpoint):
    with pytest.raises(ValueError, match="hidden_layer_dim 16 != agent's 512"):
        EgoStatusMLPAgent(checkpoint_path=str(mlp_checkpoint)).initialize()


def test_model_config_replace_names_unknown_fields():
    from diffadapter_agent.model.config import DiffAdapterConfig

    with pytest.raises(ValueError, match=r"unknown DiffAdapterConfig field\(s\): \['nosuch'\]"):
        DiffAdapterConfig.tiny().replace(nosuch=1)
    with pytest.raises(ValueError, match="nosuch"):
        DiffAdapterConfig.tiny(nosuch=1)
    assert math.isfinite(DiffAdapterConfig.tiny().replace(adapter_dim=8).adapter_dim)


def test_diffadapter_agent_with_unknown_model_field():
    from diffadapter_agent.agent import DiffAdapterAgent

    with pytest.raises(ValueError, match="nosuch_field"):
        DiffAdapterAgent(model={"nosuch_field": 1})
