"""Pure-torch BiView-Touch model: config, encoder, decoders, predictor, top module (no ROS imports)."""

from biview_touch_ros.model.biview import BiViewTouch, count_inference_flops
from biview_touch_ros.model.config import ConfigError, HeadsConfig, ModelConfig
from biview_touch_ros.model.decoder import (
    DECODERS,
    DenseFusionDecoder,
    InteractionDecoder,
    WithinHandDecoder,
    build_decoder,
)
from biview_touch_ros.model.encoder import TactileEncoder, TaxelEncoder
from biview_touch_ros.model.predictor import LatentPredictor
from biview_touch_ros.model.region import RegionEncoder

__all__ = [
    "DECODERS",
    "BiViewTouch",
    "ConfigError",
    "DenseFusionDecoder",
    "HeadsConfig",
    "InteractionDecoder",
    "LatentPredictor",
    "ModelConfig",
    "RegionEncoder",
    "TactileEncoder",
    "TaxelEncoder",
    "WithinHandDecoder",
    "build_decoder",
    "count_inference_flops",
]
