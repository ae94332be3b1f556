"""Model: the pure-torch BiView-Touch network (config, encoders, cross-hand decoders, latent predictor, EMA teacher,
functional masking, losses, readout heads, attention paths).

May import: ``core``. No ROS, no data or serving code.
"""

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
