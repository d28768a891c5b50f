"""The frozen backbone: tiny model reproducibility, offline save/load, Alpamayo-prefixed and strict loading,
freezing, and the condition stream taps against the stock forward."""
import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from transformers.models.qwen3_vl.modeling_qwen3_vl import apply_rotary_pos_emb

from diffadapter_agent.model.backbone import QwenVLBackbone, build_features, load_backbone
from diffadapter_agent.model.backbone.tiny import build_tiny_backbone, main, random_planning_samples


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    assert main(["--out", str(out)]) == 0
    return out


def _state(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _assert_same_weights(a, b):
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key].to(torch.float32), sb[key].to(torch.float32)), key


def test_tiny_backbone_is_reproducible_and_seeded():
    a, _ = build_tiny_backbone(seed=0)
    b, _ = build_tiny_backbone(seed=0)
    c, _ = build_tiny_backbone(seed=1)
    _assert_same_weights(a, b)
    w = "model.language_model.layers.0.self_attn.q_proj.weight"
    assert not torch.equal(a.state_dict()[w], c.state_dict()[w])
    cfg = a.config
    assert cfg.text_config.num_hidden_layers == 4 and cfg.text_config.hidden_size == 64
    assert cfg.vision_config.depth == 2


def test_saved_tiny_backbone_loads_offline(tiny_dir):
    backbone = load_backbone(tiny_dir, dtype="float32", local_files_only=True)
    reference, processor = build_tiny_backbone()
    _assert_same_weights(backbone.vlm, reference)
    assert backbone.processor is not None
    assert backbone.processor.tokenizer.convert_tokens_to_ids("<|image_pad|>") == reference.config.image_token_id
    assert backbone.dtype == torch.float32
    samples = random_planning_samples(2, seed=4)
    from_disk = build_features(samples, backbone.processor, backbone)
    in_memory = build_features(samples, processor, backbone)
    for name in ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw", "position_ids"):
        assert torch.equal(getattr(from_disk, name), getattr(in_memory, name)), name


def test_cli_rejects_too_few_layers(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "x"), "--num-layers", "1"]) == 2
    assert "num-layers" in capsys.readouterr().err


def _write_alpamayo(tiny_dir, out, *, drop=None, reshape=None):
    state = load_file(str(tiny_dir / "model.safetensors"))
    prefixed = {"vlm." + k: v for k, v in state.items()}
    prefixed["expert.layers.0.mlp.up_proj.weight"] = torch.zeros(4, 4)
    prefixed["action_in_proj.net.0.weight"] = torch.zeros(2, 2)
    if drop:
        del prefixed[drop]
    if reshape:
        prefixed[reshape] = torch.zeros(3, 3)
    out.mkdir()
    save_file(prefixed, str(out / "model.safetensors"))
    (out / "config.json").write_text(json.dumps({"model_type": "alpamayo1_5", "vlm_name_or_path": str(tiny_dir)}))
    return out


def test_alpamayo_prefixed_checkpoint_loads_the_vlm(tiny_dir, tmp_path):
    ckpt = _write_alpamayo(tiny_dir, tmp_path / "alpamayo")
    backbone = load_backbone(ckpt, dtype="float32", local_files_only=True)
    reference, _ = build_tiny_backbone()
    _assert_same_weights(backbone.vlm, reference)
    assert backbone.processor is not None  # from the VLM config's source


def test_strict_loading_errors_name_the_key(tiny_dir, tmp_path):
    norm = "vlm.model.language_model.norm.weight"
    with pytest.raises(ValueError, match="missing backbone keys.*language_model.norm.weight"):
        load_backbone(_write_alpamayo(tiny_dir, tmp_path / "a", drop=norm), dtype="float32", local_files_only=True)
    q = "vlm.model.language_model.layers.1.self_attn.q_proj.weight"
    with pytest.raises(ValueError, match="strict backbone loading"):
        load_backbone(_write_alpamayo(tiny_dir, tmp_path / "b", reshape=q), dtype="float32", local_files_only=True)
    # a plain Qwen3-VL directory with a stray key
    plain = tmp_path / "plain"
    plain.mkdir()
    state = load_file(str(tiny_dir / "model.safetensors"))
    state["model.language_model.extra.weight"] = torch.zeros(2)
    save_file(state, str(plain / "model.safetensors"))
    (plain / "config.json").write_text((tiny_dir / "config.json").read_text())
    with pytest.raises(ValueError, match="unexpected keys.*extra.weight"):
        load_backbone(plain, dtype="float32", with_processor=False, local_files_only=True)
    with pytest.raises(ValueError, match="vlm_config"):
        bad = tmp_path / "noconf"
        bad.mkdir()
        (bad / "config.json").write_text(json.dumps({"model_type": "alpamayo1_5"}))
        load_backbone(bad, dtype="float32", local_files_only=True)


def test_backbone_is_frozen_and_stays_in_eval_mode():
    vlm, processor = build_tiny_backbone()
    backbone = QwenVLBackbone(vlm, processor)
    backbone.train()
    assert not backbone.training and not vlm.training
    assert not any(p.requires_grad for p in vlm.parameters())
    with pytest.raises(ValueError, match="num_late_layers"):
        backbone.check_num_late(4)  # layer 0 carries the DeepStack add
    assert backbone.check_num_late(3) == 1
    with pytest.raises(ValueError, match="Qwen3VLForConditionalGeneration"):
        QwenVLBackbone(torch.nn.Linear(2, 2))


def test_condition_stream_taps_match_the_stock_forward():
    vlm, processor = build_tiny_backbone(dtype=torch.float64)
    backbone = QwenVLBackbone(vlm, processor)
    feats = build_features(random_planning_samples(2, seed=3), processor, backbone, padding_side="left")
    kwargs = dict(input_ids=feats.input_ids, attention_mask=feats.attention_mask, position_ids=feats.position_ids,
                  mm_token_type_ids=feats.mm_token_type_ids, pixel_values=feats.pixel_values,
                  image_grid_thw=feats.image_grid_thw)
    stream = backbone.condition_stream(num_late=3, **kwargs)
    with torch.no_grad():
        stock = vlm.model(**kwargs, output_hidden_states=True)
    valid = feats.attention_mask.bool()
    # hidden_states[i + 1] is layer i's output for i < L - 1 (the last entry is post-norm)
    for j, layer_idx in enumerate([1, 2]):
        assert torch.equal(stream.hidden[j][valid], stock.hidden_states[layer_idx + 1][valid])
    assert torch.equal(backbone.final_norm(stream.hidden[-1])[valid], stock.last_hidden_state[valid])
    # keys of the first late layer: k_norm(k_proj(LN(C^split))) with the stock RoPE, i.e. post-RoPE
    layer = backbone.layers[1]
    with torch.no_grad():
        x = layer.input_layernorm(stream.split_hidden)
        k = layer.self_attn.k_norm(layer.self_attn.k_proj(x).view(2, x.shape[1], -1, 16)).transpose(1, 2)
        cos, sin = backbone.rotary_emb(x, feats.position_ids)
        _, k = apply_rotary_pos_emb(k, k, cos, sin)
    assert torch.allclose(k.transpose(1, 2)[valid], stream.keys[0].transpose(1, 2)[valid], atol=1e-12)
    assert len(stream.keys) == len(stream.values) == 3
