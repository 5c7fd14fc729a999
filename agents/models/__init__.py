"""NeurRAFT networks: PointNet++ scene encoder, AdaLN long-skip transformer, the anchor flow model."""
from agents.models.anchor_flow import NUM_JOINTS, AnchorFlowModel, FlowModelConfig
from agents.models.pointnet2 import (GlobalSetAbstraction, PointNet2Encoder, SetAbstraction, ball_pairs, ball_query,
                                     farthest_point_sample, gather_points)
from agents.models.transformer import AdaLNBlock, FinalLayer, LongSkipTransformer, TimestepEmbedder, timestep_embedding

__all__ = ["FlowModelConfig", "AnchorFlowModel", "NUM_JOINTS", "PointNet2Encoder", "SetAbstraction",
           "GlobalSetAbstraction", "farthest_point_sample", "ball_pairs", "ball_query", "gather_points",
           "AdaLNBlock", "LongSkipTransformer", "FinalLayer", "TimestepEmbedder", "timestep_embedding"]
