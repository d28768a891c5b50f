"""Checkpoints: round trip, atomic replacement, strict loading and clear errors."""
import json

import pytest
import torch

from diffadapter_agent.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_trainable_weights,
    load_training_state,
    resolve_checkpoint,
    save_checkpoint,
    trainable_state_dict,
    write_latest,
)


class TwoPart(torch.nn.Module):
    """A frozen part and a trainable part, like the VLM and the adapters."""

    def __init__(self, hidden: int = 4):
        super().__init__()
        self.frozen = torch.nn.Linear(3, 3)
        self.head = torch.nn.Linear(3, hidden)
        self.frozen.requires_grad_(False)


def _save(tmp_path, module, name="ckpt", **kw):
    return save_checkpoint(tmp_path / name, trainable_state_dict(module), kind="toy", config={"hidden": 4},
                           normalization={"low": [0, 0, 0], "high": [1, 1, 1]}, **kw)


def test_round_trip_holds_only_trainable_weights(tmp_path):
    torch.manual_seed(0)
    src = TwoPart()
    path = _save(tmp_path, src)
    ckpt = load_checkpoint(path, expected_kind="toy")
    assert sorted(ckpt.tensors) == ["head.bias", "head.weight"]
    assert ckpt.config == {"hidden": 4} and ckpt.normalization["high"] == [1, 1, 1]
    dst = TwoPart()
    frozen_before = dst.frozen.weight.clone()
    load_trainable_weights(dst, ckpt)
    assert torch.equal(dst.head.weight, src.head.weight) and torch.equal(dst.head.bias, src.head.bias)
    assert torch.equal(dst.frozen.weight, frozen_before)  # the frozen part is never touched


def test_overwrite_is_whole_and_leaves_no_temporaries(tmp_path):
    a, b = TwoPart(), TwoPart()
    _save(tmp_path, a)
    _save(tmp_path, b)
    assert torch.equal(load_checkpoint(tmp_path / "ckpt").tensors["head.weight"], b.head.weight)
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]


def test_missing_unexpected_and_misshaped_keys_are_named(tmp_path):
    path = _save(tmp_path, TwoPart(hidden=4))
    ckpt = load_checkpoint(path)
    with pytest.raises(CheckpointError, match=r"mis-shaped keys \[head.bias: checkpoint \(4,\) vs model \(5,\), head.weight: checkpoint \(4, 3\) vs model \(5, 3\)\]"):
        load_trainable_weights(TwoPart(hidden=5), ckpt)
    tensors = dict(ckpt.tensors)
    tensors.pop("head.bias")
    tensors["extra.weight"] = torch.zeros(1)
    save_checkpoint(tmp_path / "bad", tensors, kind="toy", config={})
    with pytest.raises(CheckpointError) as err:
        load_trainable_weights(TwoPart(), load_checkpoint(tmp_path / "bad"))
    assert "missing keys [head.bias]" in str(err.value) and "unexpected keys [extra.weight]" in str(err.value)


def test_corrupt_or_foreign_files_give_clear_errors(tmp_path):
    path = _save(tmp_path, TwoPart())
    (path / "model.safetensors").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="model.safetensors is not a readable safetensors file"):
        load_checkpoint(path)
    path = _save(tmp_path, TwoPart(), name="c2")
    (path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json is not valid JSON"):
        load_checkpoint(path)
    path = _save(tmp_path, TwoPart(), name="c3")
    (path / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(CheckpointError, match="'format' is 'something-else'"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="holds a 'toy' checkpoint, expected 'diffadapter'"):
        load_checkpoint(_save(tmp_path, TwoPart(), name="c4"), expected_kind="diffadapter")
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "nowhere")


def test_latest_pointer_and_training_state_resume(tmp_path):
    module = TwoPart()
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-3)
    module.head(torch.ones(2, 3)).sum().backward()
    opt.step()
    run = tmp_path / "run"
    save_checkpoint(run / "checkpoints" / "step_000001", trainable_state_dict(module), kind="toy", config={},
                    optimizer=opt, trainer_state={"step": 1, "epoch": 0})
    write_latest(run / "checkpoints", "step_000001")
    assert resolve_checkpoint(run).name == "step_000001"
    fresh = TwoPart()
    opt2 = torch.optim.AdamW([p for p in fresh.parameters() if p.requires_grad], lr=1e-3)
    state = load_training_state(run, opt2)
    assert state == {"step": 1, "epoch": 0}
    a, b = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[k]["exp_avg"], b[k]["exp_avg"]) for k in a)


def test_bf16_weights_and_optimizer_state_are_stored_as_float32_and_load_back_exactly(tmp_path):
    module = TwoPart().to(torch.bfloat16)
    params = [p for p in module.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-3)
    module.head(torch.ones(2, 3, dtype=torch.bfloat16)).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "c", trainable_state_dict(module), kind="toy", config={}, optimizer=opt,
                           trainer_state={"step": 1})
    from safetensors.torch import load_file

    stored = load_file(str(path / "model.safetensors"))
    moments = {k: v for k, v in load_file(str(path / "optimizer.safetensors")).items() if "exp_avg" in k}
    assert stored and all(v.dtype == torch.float32 for v in stored.values())
    assert moments and all(v.dtype == torch.float32 for v in moments.values())
    fresh = TwoPart().to(torch.bfloat16)
    load_trainable_weights(fresh, load_checkpoint(path))
    assert all(torch.equal(a, b) for a, b in zip(module.head.parameters(), fresh.head.parameters()))
    opt2 = torch.optim.AdamW([p for p in fresh.parameters() if p.requires_grad], lr=1e-3)
    load_training_state(path, opt2)
    a, b = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert all(b[k]["exp_avg"].dtype == torch.bfloat16 and torch.equal(a[k]["exp_avg"], b[k]["exp_avg"]) for k in a)
