"""Ground truth for the perception models: one box type for generated frames and labelled photos."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GtBox:
    """Ground truth of one building in one image: the box in pixels (``x``, ``y`` its top-left
    corner, ``w`` x ``h``), its class name, an ``id`` (the building's track id in a generated
    sequence; the region's number in a labelled photo) and the visible fraction in [0, 1]."""

    id: int
    cls: str
    x: float
    y: float
    w: float
    h: float
    visibility: float = 1.0
