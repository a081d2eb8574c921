"""The result of fusing one radar target with one camera frame (§2.2–2.3): an :class:`Obstacle`.

It carries what the planner needs (§2.4): where the obstacle is, in the body frame, and how big
it is. Coordinates: body frame as in Figure 2a (origin at the flight-controller mount, ``X``
right, ``Y`` to the nose, ``Z`` up, metres); azimuth positive to the right; pixel boxes in the
image the obstacle was found in, ``(x0, y0, x1, y1)`` with the end exclusive (the box covers
columns ``x0 ≤ u < x1`` and rows ``y0 ≤ v < y1``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

Source = Literal["fused", "radar_only"]
BBox = tuple[int, int, int, int]


@dataclass(frozen=True, slots=True)
class Obstacle:
    """One obstacle: radar range and bearing, body-frame position, size, and image evidence.

    * ``t``: the caller's timestamp of the radar/image pair (seconds; fusion never reads a clock).
    * ``range_m``: the radar's range, to the face of the obstacle it reflects from.
    * ``azimuth_rad``: bearing from the radar, positive to the right. ``"fused"``: from the
      contour's centre column (the camera resolves bearing far better than the radar);
      ``"radar_only"``: the radar's.
    * ``position_m``: the reflecting point (the near face) in the body frame. A planner that
      treats it as the centre of a disc of diameter ``width_m`` errs by half a width towards
      the vehicle, i.e. safely; :attr:`centre_m` is the centre of a round obstacle.
    * ``width_m``, ``height_m``: the metric size (§2.3). ``"radar_only"``: the conservative
      fallback size of :class:`avoidd.perception.contour.ContourParams`.
    * ``bbox_px``: the box in the image (``"radar_only"``: the fallback size projected around
      the radar point, ``None`` when that point is outside the image).
    * ``source``: ``"fused"`` when a contour was found at the radar point, else ``"radar_only"``.
    * ``area_px``: edge pixels of the chosen outline, in the image searched (a reduced image,
      :func:`avoidd.perception.contour.extract`, has fewer; 0 for ``"radar_only"``).
    * ``clipped``: the contour reaches the image or search-window border, so the size is a lower
      bound.
    * ``wide``: the outline has a part wider than the search window — at least the minimum
      outline height of rows that run out of it (:func:`avoidd.perception.contour.extract`):
      a tree's crown on its trunk. ``width_m`` is then the narrow part's; the obstacle is wider
      than the camera measured (:mod:`avoidd.perception.tracker`, "Width").
    * ``one_sided``: ``"fused"``, but no row of the outline shows both of its sides (a pole
      filling the view nearer than about 4 m is two separate outlines, and the one in the
      radar's band is one side): ``width_m`` is then the fallback's stand-in, not a
      measurement, and the tracker does not size the obstacle by it.
    """

    t: float
    range_m: float
    azimuth_rad: float
    position_m: tuple[float, float, float]
    width_m: float
    height_m: float
    bbox_px: BBox | None
    source: Source
    area_px: int = 0
    clipped: bool = False
    wide: bool = False
    one_sided: bool = False

    @property
    def centre_m(self) -> tuple[float, float, float]:
        """The axis of a round obstacle (pole, trunk): half a width behind the near face."""
        x, y, z = self.position_m
        half = self.width_m / 2.0
        return (x + half * math.sin(self.azimuth_rad), y + half * math.cos(self.azimuth_rad), z)

    def as_dict(self) -> dict[str, object]:
        """A JSON-ready dict (degrees added beside radians for people)."""
        return {
            "t": self.t, "range_m": self.range_m, "azimuth_deg": math.degrees(self.azimuth_rad),
            "position_m": list(self.position_m), "width_m": self.width_m,
            "height_m": self.height_m,
            "bbox_px": list(self.bbox_px) if self.bbox_px is not None else None,
            "source": self.source, "area_px": self.area_px, "clipped": self.clipped,
            "wide": self.wide, "one_sided": self.one_sided,
        }
