"""Trainable modules of DiffAdapterVLA: trajectory embedding, history encoder, DiffAdapter, readout."""
from diffadapter_agent.model.modules.adapter import AdapterStats, DiffAdapter
from diffadapter_agent.model.modules.embedding import TrajectoryEmbedding, timestep_embedding
from diffadapter_agent.model.modules.history import HistoryEncoder, history_descriptor
from diffadapter_agent.model.modules.readout import TrajectoryReadout

__all__ = ["AdapterStats", "DiffAdapter", "HistoryEncoder", "TrajectoryEmbedding", "TrajectoryReadout",
           "history_descriptor", "timestep_embedding"]
