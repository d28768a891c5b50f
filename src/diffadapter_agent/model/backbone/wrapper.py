"""The frozen Qwen3-VL backbone: loading, freezing, and the stock condition forward with per-layer taps.

`QwenVLBackbone` wraps an **unmodified** `Qwen3VLForConditionalGeneration` (no subclass, no patched HF file).
It reaches into the named submodules (`vlm.model.visual`, `vlm.model.language_model.{layers, norm,
rotary_emb}`, `vlm.model.get_rope_index`) and runs the stock `vlm.model(...)` forward once per scene with
`use_cache=True`, recording with temporary forward hooks

* the input of the first late layer (C^{L-K}, after any DeepStack add), for the joint reference path,
* the output of every late layer (the condition states C~^{l+1} that the adapters read),

and taking each late layer's post-RoPE keys/values from the returned `DynamicCache`.

Loading (`load_backbone`):

* a Qwen3-VL directory or hub id, e.g. ``nvidia/Cosmos-Reason2-8B`` (keys ``model.*``, ``lm_head.*``);
* an Alpamayo-1.5 checkpoint directory (``config.json`` with ``model_type`` "alpamayo1_5"; keys ``vlm.*``,
  ``expert.*``, ``action_*``): the ``vlm.`` prefix is mapped away, the other modules are ignored, the VLM
  config comes from `vlm_config` (or the checkpoint's ``vlm_name_or_path``) and the vocabulary size from the
  checkpoint's embedding (155,697 for Alpamayo 1.5).

Loading is strict: a missing or mis-shaped backbone key raises ValueError naming it.

Qwen2.5-VL (`Qwen2_5_VLForConditionalGeneration`) is driven the same way (no DeepStack, q/k/v biases, no
q/k-norm, chunked M-RoPE); the paper's backbone and the default is Qwen3-VL.
"""
from __future__ import annotations

import json
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple, Union

import torch
from safetensors import safe_open
from torch import nn
from transformers import AutoConfig, Qwen2_5_VLForConditionalGeneration, Qwen3VLConfig, Qwen3VLForConditionalGeneration

from diffadapter_agent.model.backbone.processor import load_processor
from diffadapter_agent.model.backbone.slots import BIN_TOKENS, SLOT_TOKENS, has_scene_slots
from diffadapter_agent.model.checkpoint import key_problems
from diffadapter_agent.model.config import resolve_dtype

# the VLM families the wrapper drives (model_type -> class); the paper's backbone is Qwen3-VL
MODEL_CLASSES = {"qwen3_vl": Qwen3VLForConditionalGeneration, "qwen2_5_vl": Qwen2_5_VLForConditionalGeneration}
ALPAMAYO_VLM_PREFIX = "vlm."
ALPAMAYO_EMBED_KEY = "vlm.model.language_model.embed_tokens.weight"


@dataclass(frozen=True)
class ConditionStream:
    """What one stock condition forward leaves behind for the K late layers (all detached, no grad).

    keys/values: K x (B, kv_heads, Lc, head_dim), post-k_norm and post-RoPE; hidden: K x (B, Lc, D), the
    output of each late layer (before the final norm); split_hidden: (B, Lc, D), the input of the first late
    layer.
    """

    keys: Tuple[torch.Tensor, ...]
    values: Tuple[torch.Tensor, ...]
    hidden: Tuple[torch.Tensor, ...]
    split_hidden: torch.Tensor


class QwenVLBackbone(nn.Module):
    """A frozen Qwen3-VL (or Qwen2.5-VL) in eval mode.

    Its parameters never require grad; `train()` keeps it in eval mode.
    """

    def __init__(self, vlm: nn.Module, processor: Any = None):
        super().__init__()
        if not isinstance(vlm, tuple(MODEL_CLASSES.values())):
            raise ValueError(f"the backbone must be one of {[c.__name__ for c in MODEL_CLASSES.values()]}, "
                             f"got {type(vlm).__name__}")
        self.vlm = vlm
        self.processor = processor
        self.vlm.requires_grad_(False)
        self.vlm.eval()

    def train(self, mode: bool = True) -> "QwenVLBackbone":
        super().train(False)  # frozen: dropout etc. stay off whatever the caller asks
        return self

    # ------------------------------------------------------------------------------------------------ anatomy

    @property
    def text_model(self) -> nn.Module:
        return self.vlm.model.language_model

    @property
    def layers(self) -> nn.ModuleList:
        return self.text_model.layers

    @property
    def num_layers(self) -> int:
        return len(self.layers)

    @property
    def hidden_size(self) -> int:
        return self.vlm.config.text_config.hidden_size

    @property
    def final_norm(self) -> nn.Module:
        return self.text_model.norm

    @property
    def rotary_emb(self) -> nn.Module:
        return self.text_model.rotary_emb

    @property
    def dtype(self) -> torch.dtype:
        return self.text_model.embed_tokens.weight.dtype

    @property
    def num_deepstack_layers(self) -> int:
        """Text layers after which DeepStack visual features are added (layers 0 .. n-1)."""
        return len(getattr(self.vlm.config.vision_config, "deepstack_visual_indexes", ()) or ())

    def check_num_late(self, num_late: int) -> int:
        """Validate K against this backbone; returns the split index L - K."""
        split = self.num_layers - num_late
        if num_late < 1 or split < self.num_deepstack_layers:
            most = self.num_layers - self.num_deepstack_layers
            raise ValueError(f"num_late_layers ({num_late}) must be in [1, {most}] for this backbone"
                             f" ({self.num_layers} text layers; DeepStack adds after the first "
                             f"{self.num_deepstack_layers}, which must stay in the condition-only part)")
        return split

    # ---------------------------------------------------------------------------------------------- positions

    def rope_index(self, input_ids: torch.Tensor, mm_token_type_ids: torch.Tensor,
                   image_grid_thw: Optional[torch.Tensor], attention_mask: torch.Tensor) -> torch.Tensor:
        """Explicit 3D M-RoPE positions (3, B, L) of a padded batch (pads get 0), from the stock `get_rope_index`."""
        positions, _ = self.vlm.model.get_rope_index(input_ids, mm_token_type_ids, image_grid_thw,
                                                     attention_mask=attention_mask)
        return positions

    # -------------------------------------------------------------------------------------- condition stream

    @torch.no_grad()
    def condition_stream(self, *, input_ids: torch.Tensor, attention_mask: torch.Tensor, position_ids: torch.Tensor,
                         mm_token_type_ids: torch.Tensor, pixel_values: Optional[torch.Tensor],
                         image_grid_thw: Optional[torch.Tensor], num_late: int) -> ConditionStream:
        """Run the stock condition forward once and keep what the last `num_late` layers need."""
        split = self.check_num_late(num_late)
        late = list(range(split, self.num_layers))
        outputs: Dict[int, torch.Tensor] = {}
        split_input: List[torch.Tensor] = []

        def keep_output(idx: int):
            def hook(_module, _args, output):
                outputs[idx] = output[0] if isinstance(output, tuple) else output
            return hook

        def keep_input(_module, args, kwargs):
            split_input.append(args[0] if args else kwargs["hidden_states"])

        handles = [self.layers[i].register_forward_hook(keep_output(i)) for i in late]
        handles.append(self.layers[split].register_forward_pre_hook(keep_input, with_kwargs=True))
        try:
            out = self.vlm.model(input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids,
                                 mm_token_type_ids=mm_token_type_ids, pixel_values=pixel_values,
                                 image_grid_thw=image_grid_thw, use_cache=True)
        finally:
            for handle in handles:
                handle.remove()
        cache = out["cache"] if "cache" in out else out["past_key_values"]
        keys = tuple(cache.layers[i].keys for i in late)
        values = tuple(cache.layers[i].values for i in late)
        return ConditionStream(keys=keys, values=values, hidden=tuple(outputs[i] for i in late),
                               split_hidden=split_input[0])


    # ------------------------------------------------------------------------------------------- scene slots

    @torch.no_grad()
    def slot_answers(self, final_hidden: torch.Tensor, input_ids: torch.Tensor) -> torch.Tensor:
        """The VLM's answer at each scene slot, as a distribution over the answer bins.

        final_hidden (B, L, D): the last layer's output (before the final norm); input_ids (B, L), each row
        holding every `SLOT_TOKENS` once. Returns (B, S, V) float32: softmax over the `BIN_TOKENS` rows of the
        frozen LM head's logits of the final-normed state at slot s, S = len(SLOT_TOKENS), V = len(BIN_TOKENS),
        the same logits the pretraining taught and its evaluation decodes.
        """
        tokenizer = getattr(self.processor, "tokenizer", None)
        if not has_scene_slots(tokenizer):
            raise ValueError("slot answers need a backbone whose tokenizer has the scene-slot and answer-bin tokens "
                             "(a mini-VLM pretrained with --questions slots)")
        slot_ids = torch.tensor(tokenizer.convert_tokens_to_ids(list(SLOT_TOKENS)), device=input_ids.device)
        bin_ids = torch.tensor(tokenizer.convert_tokens_to_ids(list(BIN_TOKENS)), device=final_hidden.device)
        hits = input_ids[:, None, :] == slot_ids[None, :, None]  # (B, S, L)
        counts = hits.sum(dim=-1)
        if not bool((counts == 1).all()):
            raise ValueError(f"every prompt must hold each scene-slot token once, got counts {counts.tolist()}")
        where = hits.int().argmax(dim=-1)  # (B, S) position of slot s
        states = torch.gather(final_hidden, 1, where[..., None].expand(-1, -1, final_hidden.shape[-1]))
        head = self.vlm.get_output_embeddings()
        logits = self.final_norm(states) @ head.weight[bin_ids].T  # (B, S, V)
        if getattr(head, "bias", None) is not None:
            logits = logits + head.bias[bin_ids]
        return torch.softmax(logits.float(), dim=-1)


@contextmanager
def attention_implementation(backbone: QwenVLBackbone, name: str) -> Iterator[None]:
    """Temporarily switch the text model's attention kernel (FlashAttention cannot take a custom 4D mask)."""
    config = backbone.vlm.config.text_config
    before = config._attn_implementation
    if before == name:
        yield
        return
    config._attn_implementation = name
    try:
        yield
    finally:
        config._attn_implementation = before


# ------------------------------------------------------------------------------------------------------ loading


def _read_json(path: Path) -> Dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from exc


def _is_alpamayo_dir(source: Union[str, Path]) -> bool:
    config_file = Path(source) / "config.json"
    if not config_file.is_file():
        return False
    return str(_read_json(config_file).get("model_type", "")).startswith("alpamayo")


def _checkpoint_tensor_shape(directory: Path, key: str) -> Optional[Tuple[int, ...]]:
    """Shape of `key` in the directory's safetensors (single file or sharded index), without loading it."""
    index = directory / "model.safetensors.index.json"
    if index.is_file():
        shard = _read_json(index).get("weight_map", {}).get(key)
        files = [directory / shard] if shard else []
    else:
        files = sorted(directory.glob("*.safetensors"))
    for file in files:
        with safe_open(str(file), framework="pt") as handle:
            if key in handle.keys():
                return tuple(handle.get_slice(key).get_shape())
    return None


def _check_loading_info(source: Any, info: Dict[str, Any], *, ignore_unexpected_prefixes: Tuple[str, ...] = ()
                        ) -> None:
    missing = sorted(info.get("missing_keys", ()))
    mismatched = sorted(str(item) for item in info.get("mismatched_keys", ()))
    unexpected = sorted(k for k in info.get("unexpected_keys", ()) if not k.startswith(ignore_unexpected_prefixes))
    problems = key_problems(missing, unexpected, mismatched, missing_label="missing backbone keys")
    if info.get("error_msgs"):
        problems.append(f"errors {list(info['error_msgs'])[:4]}")
    if problems:
        raise ValueError(f"strict backbone loading from {str(source)!r} failed: " + "; ".join(problems))


def _model_class(source: Any, local_files_only: bool) -> type:
    try:
        model_type = AutoConfig.from_pretrained(str(source), local_files_only=local_files_only).model_type
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read a model config from {str(source)!r}: {exc}") from exc
    if model_type not in MODEL_CLASSES:
        raise ValueError(f"{str(source)!r} holds a {model_type!r} model; supported: {sorted(MODEL_CLASSES)}")
    return MODEL_CLASSES[model_type]


def _from_pretrained(source: Any, cls: type = Qwen3VLForConditionalGeneration, **kwargs: Any
                     ) -> Tuple[nn.Module, Dict[str, Any]]:
    try:
        return cls.from_pretrained(source, output_loading_info=True, **kwargs)
    except RuntimeError as exc:  # transformers raises RuntimeError on size mismatches
        raise ValueError(f"strict backbone loading from {str(source)!r} failed: {exc}") from exc


def load_backbone(source: Union[str, Path], *, dtype: str = "bfloat16", attn_implementation: str = "sdpa",
                  vlm_config: Union[str, Path, Qwen3VLConfig, None] = None, with_processor: bool = True,
                  processor_source: Union[str, Path, None] = None, local_files_only: bool = False,
                  device: Union[str, torch.device, None] = None) -> QwenVLBackbone:
    """Load a frozen Qwen3-VL backbone from a directory / hub id, or the VLM inside an Alpamayo-1.5 checkpoint.

    Args:
        source: a Qwen3-VL checkpoint (directory or hub id such as "nvidia/Cosmos-Reason2-8B"), or an Alpamayo
            checkpoint directory (detected from its config.json ``model_type``).
        dtype: "bfloat16" | "float32" | "float64" | "float16".
        attn_implementation: the kernel of the condition forward ("sdpa" or "eager"; "flash_attention_2" also
            works for the condition pass, the joint path then switches to sdpa).
        vlm_config: Alpamayo only: the Qwen3-VL config (object, directory or hub id). Default: the checkpoint's
            ``vlm_name_or_path``.
        with_processor: also load the image-only processor (from `processor_source`, default `source`; for
            Alpamayo, default the VLM config's source).
        local_files_only: never contact a hub.
    """
    torch_dtype = resolve_dtype(dtype)
    common = dict(dtype=torch_dtype, attn_implementation=attn_implementation, local_files_only=local_files_only)
    if _is_alpamayo_dir(source):
        directory = Path(source)
        meta = _read_json(directory / "config.json")
        config_source = vlm_config if vlm_config is not None else meta.get("vlm_name_or_path")
        if config_source is None:
            raise ValueError(f"{directory}: an Alpamayo checkpoint needs `vlm_config` (its config.json names no "
                             "vlm_name_or_path)")
        if isinstance(config_source, Qwen3VLConfig):
            config = Qwen3VLConfig.from_dict(config_source.to_dict())
        else:
            config = Qwen3VLConfig.from_pretrained(str(config_source), local_files_only=local_files_only)
        shape = _checkpoint_tensor_shape(directory, ALPAMAYO_EMBED_KEY)
        if shape is None:
            raise ValueError(f"{directory}: no {ALPAMAYO_EMBED_KEY!r} in the checkpoint (not an Alpamayo VLM?)")
        config.text_config.vocab_size = int(shape[0])  # Alpamayo 1.5 extends the vocabulary (155,697)
        vlm, info = _from_pretrained(str(directory), config=config, key_mapping={r"^vlm\.": ""}, **common)
        _check_loading_info(source, info, ignore_unexpected_prefixes=_non_vlm_prefixes(directory))
        default_processor = None if isinstance(config_source, Qwen3VLConfig) else config_source
    else:
        vlm, info = _from_pretrained(str(source), _model_class(source, local_files_only), **common)
        _check_loading_info(source, info)
        default_processor = source
    processor = None
    if with_processor:
        proc_source = processor_source if processor_source is not None else default_processor
        if proc_source is None:
            raise ValueError("with_processor=True needs processor_source when vlm_config is a config object")
        processor = load_processor(proc_source, local_files_only=local_files_only)
    backbone = QwenVLBackbone(vlm, processor)
    if device is not None:
        backbone.to(device)
    return backbone


def _non_vlm_prefixes(directory: Path) -> Tuple[str, ...]:
    """Top-level prefixes of the checkpoint's non-VLM modules (``expert.``, ``action_in_proj.``, ...), ignored."""
    heads = set()
    for file in sorted(directory.glob("*.safetensors")):
        with safe_open(str(file), framework="pt") as handle:
            heads.update(key.split(".", 1)[0] + "." for key in handle.keys()
                         if not key.startswith(ALPAMAYO_VLM_PREFIX))
    return tuple(sorted(heads))
