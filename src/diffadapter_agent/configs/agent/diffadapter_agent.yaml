# DiffAdapterVLA as a NAVSIM agent. Found by NAVSIM's scripts with
#   hydra.searchpath="[pkg://diffadapter_agent.configs,pkg://navsim.planning.script.config.common]" agent=diffadapter_agent
# (see docs/navsim-usage.md). Every key is a DiffAdapterAgent constructor argument.
_target_: diffadapter_agent.agent.DiffAdapterAgent
_convert_: all

checkpoint_path: null        # checkpoint directory or diffadapter-train run; fixes backbone + model settings
backbone: tiny               # "tiny" (offline toy Qwen3-VL) or a local Cosmos-Reason2-8B / Alpamayo-1.5 path
backbone_config: null        # Alpamayo-1.5 only, if its config.json names no vlm_name_or_path: Qwen3-VL config dir
backbone_dtype: null         # null = float32; bfloat16 for the 8B model on GPU (trainable heads stay float32)
model: null                  # DiffAdapterConfig overrides, e.g. {num_late_layers: 12}
sampler: null                # SamplerConfig overrides, e.g. {num_steps: 5, method: x0_projection}
device: cpu                  # where initialize() puts the model: cpu | cuda | cuda:N
seed: 0                      # base seed of the per-scene sampling noise
max_prompt_tokens: null      # fixed feature length (null: 512 tiny, 4096 otherwise)
min_pixels: null             # processor image-area bounds [px] (null: the backbone's)
max_pixels: null
normalization_path: null     # pose statistics JSON for NAVSIM's trainer (diffadapter-train --write-normalization)
# get_optimizers() under NAVSIM's run_training.py (the paper's SFT settings)
lr: 1.0e-05
min_lr: 1.0e-06
warmup_steps: 500
total_steps: 10000           # set to epochs x steps per epoch of your run
weight_decay: 1.0e-04
