"""Official CUT3R ``.pth`` checkpoints -> Flax params, without torch: the reader, the key table, the converter."""

from .converter import (
    ConversionError,
    convert_checkpoint,
    load_converted,
    params_to_state_dict,
    read_official,
    save_converted,
    state_dict_to_params,
)
from .errors import CheckpointError
from .pth_reader import Checkpoint, read_checkpoint

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "ConversionError",
    "convert_checkpoint",
    "load_converted",
    "params_to_state_dict",
    "read_checkpoint",
    "read_official",
    "save_converted",
    "state_dict_to_params",
]
