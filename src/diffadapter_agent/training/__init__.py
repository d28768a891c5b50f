"""Training of DiffAdapterVLA's trainable modules: SFT and DiffGRPO RFT as sibling trainers on shared plumbing.

    sft.py             SFT: ``TrainConfig``, ``SFTTrainer`` (DDPM loss loop), ``train`` (the run), validation
    rft/               RFT: ``RFTTrainer`` (DiffGRPO loop), ``run_rft`` (the run), GRPO, anchors, rewards, policy,
                       step/eval records and curves (docs/diffgrpo.md)
    data.py            split preparation shared by both: feature cache entries, scoring scenes, log hold-out
    runlog.py          the one run log (append-only JSON lines, atomic truncation on resume)
    distributed.py     device resolution and the torchrun collectives (flat gradient all-reduce, no DDP)
    optim.py           AdamW and the warm-up + cosine learning rate
    lightning_export.py  exports this project's checkpoints from NAVSIM's own Lightning training
    sft_cli.py, rft_cli.py  the console scripts ``diffadapter-train`` and ``diffadapter-rft``

Nothing is imported here, so that the agent can use :mod:`.optim` and :mod:`.distributed` (NAVSIM's training hooks,
the device check) without loading the trainers, which import the agent.
"""
