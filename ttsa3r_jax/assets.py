"""Where the bundled assets live in the installed package (``ttsa3r_jax/examples/``); every module reads the paths
from here."""

from __future__ import annotations

from pathlib import Path

EXAMPLES_DIR = Path(__file__).resolve().parent / "examples"
#: the 6 example photos (``frame_0001.jpg`` ...), what ``ttsa3r demo --photos`` reconstructs
EXAMPLE_PHOTOS_DIR = EXAMPLES_DIR
#: the bundled default model: a small CUT3R trained on synthetic rooms (``training/README.md``)
DEFAULT_MODEL_DIR = EXAMPLES_DIR / "default_model"
#: the default model's one bundled layout: the official CUT3R checkpoint layout, which ``load_model`` reads
#: directly and ``ttsa3r convert`` turns into a converted (orbax) directory on demand
DEFAULT_MODEL = DEFAULT_MODEL_DIR / "cut3r_small_synthetic.pth"
#: how the default model was trained: recipe, steps, stages (written when it is bundled)
DEFAULT_MODEL_CARD = DEFAULT_MODEL_DIR / "model_card.json"
#: the demo's input: one held-out synthetic sequence with its ground truth (``synthetic.clips.DEMO_SEQUENCE``)
DEMO_SEQUENCE_DIR = EXAMPLES_DIR / "synthetic_room"
GROUND_TRUTH_NAME = "ground_truth.npz"
