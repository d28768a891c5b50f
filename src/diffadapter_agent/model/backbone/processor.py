"""An image-only Qwen3-VL processor that needs neither torchvision nor a hub download.

`Qwen3VLProcessor` insists on a video processor, and the only one transformers 5.x ships needs torchvision.
The planner never feeds video, so `ImageOnlyQwen3VLProcessor` declares just the image processor and the
tokenizer; everything else (expanding `<|image_pad|>` to the image's token count, `mm_token_type_ids`,
padding) is the stock Qwen3-VL processor code. `load_processor(path)` builds it from any directory that holds
a tokenizer and a `preprocessor_config.json` (the tiny backbone, a Cosmos-Reason2-8B / Qwen3-VL snapshot).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

from transformers import AutoTokenizer, Qwen3VLProcessor
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil


class ImageOnlyQwen3VLProcessor(Qwen3VLProcessor):
    """`Qwen3VLProcessor` without the video processor (PIL image backend, no torchvision)."""

    @classmethod
    def get_attributes(cls):
        return ["image_processor", "tokenizer"]

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        super().__init__(image_processor, tokenizer, None, chat_template=chat_template, **kwargs)


def load_processor(path: Union[str, Path], *, min_pixels: Optional[int] = None,
                   max_pixels: Optional[int] = None, local_files_only: bool = False) -> ImageOnlyQwen3VLProcessor:
    """Tokenizer + PIL image processor from `path` (a directory or hub id), optionally re-bounding the image size.

    `min_pixels` / `max_pixels` [pixels] bound the resized image area and so the image-token count
    (tokens = H·W / (patch·merge)^2 after resizing to multiples of patch·merge).
    """
    try:
        tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=local_files_only)
        image_processor = Qwen2VLImageProcessorPil.from_pretrained(str(path), local_files_only=local_files_only)
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot load a Qwen-VL tokenizer/image processor from {str(path)!r}: {exc}") from exc
    if min_pixels is not None or max_pixels is not None:
        size = dict(image_processor.size)
        if min_pixels is not None:
            size["shortest_edge"] = int(min_pixels)
        if max_pixels is not None:
            size["longest_edge"] = int(max_pixels)
        image_processor.size = size
    return ImageOnlyQwen3VLProcessor(image_processor, tokenizer,
                                     chat_template=getattr(tokenizer, "chat_template", None))
