"""The same exactness on a tiny Qwen2.5-VL backbone (q/k/v biases, no q/k-norm, chunked M-RoPE, no DeepStack)."""
import pytest
import torch

from diffadapter_agent.model.backbone import QwenVLBackbone, build_features, load_backbone
from diffadapter_agent.model.backbone.tiny import build_tiny_qwen25_backbone, random_planning_samples
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.vla import DiffAdapterVLA

N = 2


@pytest.fixture(scope="module")
def setup():
    vlm, processor = build_tiny_qwen25_backbone(dtype=torch.float64)
    backbone = QwenVLBackbone(vlm, processor)
    model = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny(dtype="float64", num_late_layers=3))
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.trainable_parameters():
            p.add_(0.15 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return backbone, model


def test_qwen25_fast_equals_joint_and_condition_equals_stock(setup):
    backbone, model = setup
    assert backbone.num_deepstack_layers == 0 and model.split == 1
    samples = random_planning_samples(2, seed=2)
    feats = build_features(samples, backbone.processor, backbone, padding_side="left")
    cache = model.encode_condition(feats)
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(2 * N, 8, 3, generator=gen, dtype=torch.float64)
    s = torch.tensor([3, 40, 77, 99])
    fast = model.predict_eps(cache, x, s)
    joint = model.joint_forward(cache, x, s)
    assert (fast - joint.eps).abs().max().item() <= 1e-9
    rows = torch.arange(2).repeat_interleave(N)
    valid = cache.valid[rows]
    for j, cond in enumerate(joint.condition_hidden):
        assert (cond - cache.hidden[j][rows])[valid].abs().max().item() <= 1e-12
    for i, sample in enumerate(samples):  # padded batch == each sample alone
        alone = model.encode_condition(build_features([sample], backbone.processor, backbone))
        part = slice(i * N, (i + 1) * N)
        assert (model.predict_eps(alone, x[part], s[part]) - fast[part]).abs().max().item() <= 1e-9


def test_qwen25_directory_loads(tmp_path):
    vlm, processor = build_tiny_qwen25_backbone()
    vlm.save_pretrained(tmp_path)
    processor.save_pretrained(tmp_path)
    backbone = load_backbone(tmp_path, dtype="float32", local_files_only=True)
    assert type(backbone.vlm) is type(vlm)
    assert torch.equal(backbone.vlm.lm_head.weight, vlm.lm_head.weight)
    assert backbone.processor.image_processor.patch_size == 14
