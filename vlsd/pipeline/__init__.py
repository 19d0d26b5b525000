"""The one path from CAN frames to estimator windows (daemon, replay, training, evaluation):

decode (J1939 codec) -> signal state -> resampling onto a fixed grid -> gate -> windows.
"""

from vlsd.pipeline.config import FEATURES, PipelineConfig
from vlsd.pipeline.core import Pipeline, PipelineStats, Window

__all__ = ["FEATURES", "Pipeline", "PipelineConfig", "PipelineStats", "Window"]
