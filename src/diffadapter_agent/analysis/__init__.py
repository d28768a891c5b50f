"""Analysis of trained models: figures of the layer-wise adapter diagnostics and training curves (:mod:`.plots`)."""
