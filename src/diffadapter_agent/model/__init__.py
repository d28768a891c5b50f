"""The model layer: DiffAdapterVLA and everything it is built from, with no NAVSIM in sight.

    config.py      `DiffAdapterConfig` (what shapes the network) and dtype names
    vla.py         `DiffAdapterVLA` (frozen backbone + trainable heads): `encode_condition`, `predict_eps`;
                   `ConditionCache`, the per-scene-batch condition, with `stack` / `unbatch`
    planner.py     `DiffusionPlanner`: the network + noise schedule + sampler + pose normalisation, i.e.
                   batched sampling and the training loss on `ConditionFeatures`
    attention.py   the asymmetric joint mask
    checkpoint.py  the checkpoint directory format (docs/checkpoint-format.md), the backbone fingerprint
    params.py      parameter accounting (`python -m diffadapter_agent.model.params`)
    backbone/      the frozen Qwen3-VL (wrapper, tiny offline model, prompt -> `ConditionFeatures`)
    modules/       the trainable modules (trajectory embedding, history encoder, DiffAdapter, readout)
    diffusion/     noise schedule, samplers, pose normalisation

Nothing is imported here, so `import diffadapter_agent.model.diffusion` does not pull in transformers (the main
names are exported lazily by `diffadapter_agent` itself).
"""
