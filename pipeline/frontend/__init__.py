"""Vision front end of the rendered mode: corners -> stereo matches -> tracks -> 3-D points.

Public API: :class:`FrontEnd` (``process(t, img_left, img_right) -> (StereoFrame,
FrameObservations)``), :class:`FrontEndConfig`, :class:`FrameObservations`.
"""

from pipeline.frontend.config import FrontEndConfig
from pipeline.frontend.frontend import FrameObservations, FrontEnd, Timing

__all__ = ["FrontEnd", "FrontEndConfig", "FrameObservations", "Timing"]
