"""attnscope_recorder: record attention and its gradients from PyTorch policies into attnscope
episode files (docs/FORMAT.md).

The parts: `capture` (module selection, hooks, the MHA forward), `targets` (targets, series,
taps), `recording` (`StepRecord`, one step), `writer` (FORMAT.md), `checks` (degenerate
targets), `recorder` (`Recorder`, which puts them together), `relevancy` (the NumPy reference);
apart from these, `policies`, `encoders`, `libero` and `baku_repo` (BAKU's own code) use them.
"""

__version__ = "0.1.0"

from .errors import RecorderError  # noqa: E402
from .writer import EpisodeWriter, FormatError, Tokens, FORMAT, FORMAT_VERSION  # noqa: E402
from .checks import TargetWarning  # noqa: E402
from .recording import StepRecord  # noqa: E402
from .targets import Target  # noqa: E402
from .capture.select import select_modules  # noqa: E402
from .recorder import Recorder  # noqa: E402

__all__ = [
    "EpisodeWriter",
    "FormatError",
    "Tokens",
    "FORMAT",
    "FORMAT_VERSION",
    "Recorder",
    "RecorderError",
    "StepRecord",
    "Target",
    "TargetWarning",
    "select_modules",
    "__version__",
]
