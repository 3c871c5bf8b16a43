"""TTSA3R / TTT3R / CUT3R streaming 3D reconstruction in JAX/Flax, numerically matching the official PyTorch code."""

from .api import query, reconstruct, reconstruct_sweep
from .core.gates import GateConfig, gate_config
from .core.predictions import Predictions
from .core.sequence import StreamState, forward
from .core.spec import PoseChaining, ReadOnly, ResetPose, RunSpec
from .core.stacking import Stacking
from .geometry import ray_map
from .images import load_images
from .loading import Model, load_model, with_dtype
from .model.config import ModelConfig, cut3r_224_linear, cut3r_512_dpt, parse_config_string
from .streaming import Reconstructor
from .training.default_model import load_default_model  # the bundled synthetic-trained model

__all__ = [
    "Model",
    "Predictions",
    "RunSpec",
    "PoseChaining",
    "ReadOnly",
    "ResetPose",
    "Stacking",
    "Reconstructor",
    "load_model",
    "reconstruct",
    "reconstruct_sweep",
    "forward",
    "query",
    "ray_map",
    "StreamState",
    "with_dtype",
    "ModelConfig",
    "cut3r_224_linear",
    "cut3r_512_dpt",
    "parse_config_string",
    "GateConfig",
    "gate_config",
    "load_images",
    "load_default_model",
]
__version__ = "0.1.0"
