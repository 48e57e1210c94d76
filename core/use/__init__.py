"""Using a model: projection and reconstruction, handle-based editing, marker fitting and
tracking, and fitted sequences.
"""

from .closeness import (
    METRICS as CLOSENESS_METRICS,
)
from .editing import (
    Edit,
    check_handles,
    edit,
)
from .fitting import (
    FitOptions,
    Fitter,
    FrameFit,
    check_markers,
    fit_markers,
    reconstruct_frame,
)
from .local_projection import (
    local_projection,
)
from .playback import (
    decode_frames,
)
from .playback_plan import (
    DEFAULT_PLAYBACK_TOLERANCE,
    PlaybackPlan,
    PlayedFrame,
    play_frames,
)
from .projection import (
    Projection,
    ProjectionStats,
    apply_rigid,
    project,
    reconstruct,
)
from .projection_options import (
    ProjectionOptions,
)
from .rescaling import (
    rescale,
)
from .sequence import (
    DEGENERATE_FLAGS,
    FALLBACK_FLAGS,
    PROVISIONAL_FLAGS,
    FittedSequence,
    FrameRecord,
    load_sequence,
    save_sequence,
)
from .stream_fitting import (
    StreamFitter,
)

__all__ = [
    "CLOSENESS_METRICS",
    "DEFAULT_PLAYBACK_TOLERANCE",
    "DEGENERATE_FLAGS",
    "Edit",
    "FALLBACK_FLAGS",
    "FitOptions",
    "FittedSequence",
    "Fitter",
    "FrameFit",
    "FrameRecord",
    "PROVISIONAL_FLAGS",
    "PlaybackPlan",
    "PlayedFrame",
    "Projection",
    "ProjectionOptions",
    "ProjectionStats",
    "StreamFitter",
    "apply_rigid",
    "check_handles",
    "check_markers",
    "decode_frames",
    "edit",
    "fit_markers",
    "load_sequence",
    "local_projection",
    "play_frames",
    "project",
    "reconstruct",
    "reconstruct_frame",
    "rescale",
    "save_sequence",
]
