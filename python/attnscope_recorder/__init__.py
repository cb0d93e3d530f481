"""attnscope_recorder: record attention and its gradients from PyTorch policies into attnscope
episode files (see FORMAT.md in the project's shared docs)."""

__version__ = "0.1.0"

from .writer import EpisodeWriter, FormatError, Tokens, FORMAT, FORMAT_VERSION  # noqa: E402
from .recorder import Recorder, RecorderError, Target, select_modules  # noqa: E402

__all__ = [
    "EpisodeWriter",
    "FormatError",
    "Tokens",
    "FORMAT",
    "FORMAT_VERSION",
    "Recorder",
    "RecorderError",
    "Target",
    "select_modules",
    "__version__",
]
