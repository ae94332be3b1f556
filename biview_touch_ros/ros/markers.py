"""``~/markers``: both hands drawn in the canonical layout for RViz / Foxglove.

Per hand (marker namespace ``left`` / ``right``), three markers in ``style.frame_id``:

* id 0 ``POINTS``: every taxel at its canonical 2-D coordinate (metres), coloured by its reading in
  the window's last frame;
* id 1 ``SPHERE_LIST``: one sphere per region at the region centroid, coloured by the region's
  contact intensity = mean reading of its taxels in the last frame / ``style.intensity_full_scale``,
  clipped to [0, 1] (a measured input quantity: the model predicts contact per hand, not per region);
* id 2 ``TEXT_VIEW_FACING``: the predicted phase with its probability and the contact probability.

The canonical layout is mirrored so that both hands have the thumb on the same side; for display
the left hand is mirrored back (x -> -x) and the hands sit ``style.hand_spacing_m`` apart along x.
Colours run linearly from :data:`LOW_COLOUR` (0) to :data:`HIGH_COLOUR` (1). The static geometry
is built once; :meth:`HandMarkers.build` only updates colours, text and stamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.ros.messages import ns_to_stamp

LOW_COLOUR = np.array([0.15, 0.35, 0.95], dtype=np.float64)  # rgb at intensity 0 (blue)
HIGH_COLOUR = np.array([1.0, 0.15, 0.1], dtype=np.float64)  # rgb at intensity 1 (red)
_TEXT_COLOUR = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class MarkerStyle:
    """Display settings (from the node's ``markers.*`` parameters); lengths in metres."""

    frame_id: str
    hand_spacing_m: float
    intensity_full_scale: float
    point_size_m: float
    region_size_m: float
    text_height_m: float

    def __post_init__(self) -> None:
        for name in ("hand_spacing_m", "intensity_full_scale", "point_size_m", "region_size_m", "text_height_m"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"MarkerStyle.{name} must be > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class HandSummary:
    """What the text marker of one hand shows."""

    phase: str
    phase_prob: float
    contact_prob: float


def intensity_colours(intensity: np.ndarray) -> np.ndarray:
    """(N,) intensities in [0, 1] -> (N, 3) rgb, linear from LOW_COLOUR to HIGH_COLOUR."""
    x = np.clip(np.asarray(intensity, dtype=np.float64), 0.0, 1.0)[:, None]
    return LOW_COLOUR[None, :] * (1.0 - x) + HIGH_COLOUR[None, :] * x


class HandMarkers:
    """Builds the ``~/markers`` MarkerArray for one layout and style (reuses its message objects)."""

    def __init__(self, layout: HandLayout, style: MarkerStyle) -> None:
        self.layout = layout
        self.style = style
        self._region_of_taxel = np.asarray(layout.region_of_taxel, dtype=np.int64)
        self._region_sizes = np.bincount(self._region_of_taxel, minlength=layout.num_regions).astype(np.float64)
        coords = np.asarray(layout.coordinates, dtype=np.float64)
        cents = np.asarray(layout.region_centroids, dtype=np.float64)
        half = 0.5 * float(style.hand_spacing_m)
        self._markers: dict[str, tuple[Marker, Marker, Marker]] = {}
        for hand, sign, offset in (("left", -1.0, -half), ("right", 1.0, half)):
            taxels = self._marker(hand, 0, Marker.POINTS, style.point_size_m)
            taxels.points = [Point(x=sign * x + offset, y=y, z=0.0) for x, y in coords]
            taxels.colors = [ColorRGBA(a=1.0) for _ in range(coords.shape[0])]
            regions = self._marker(hand, 1, Marker.SPHERE_LIST, style.region_size_m)
            regions.points = [Point(x=sign * x + offset, y=y, z=0.0) for x, y in cents]
            regions.colors = [ColorRGBA(a=0.8) for _ in range(cents.shape[0])]
            text = self._marker(hand, 2, Marker.TEXT_VIEW_FACING, style.text_height_m)
            text.pose.position = Point(x=offset, y=float(coords[:, 1].max()) + 2.0 * style.text_height_m, z=0.0)
            text.color = ColorRGBA(r=_TEXT_COLOUR[0], g=_TEXT_COLOUR[1], b=_TEXT_COLOUR[2], a=1.0)
            self._markers[hand] = (taxels, regions, text)

    def _marker(self, hand: str, marker_id: int, kind: int, size: float) -> Marker:
        m = Marker()
        m.header.frame_id = self.style.frame_id
        m.ns = hand
        m.id = marker_id
        m.type = kind
        m.action = Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = float(size)
        m.frame_locked = False
        return m

    def region_intensity(self, frame: np.ndarray) -> np.ndarray:
        """(C,) last-frame readings -> (K,) region contact intensity in [0, 1]."""
        sums = np.bincount(self._region_of_taxel, weights=np.asarray(frame, dtype=np.float64),
                           minlength=self.layout.num_regions)
        mean = sums / np.maximum(self._region_sizes, 1.0)
        return np.clip(mean / float(self.style.intensity_full_scale), 0.0, 1.0)

    def build(
        self, stamp_ns: int, frames: dict[str, np.ndarray], summaries: dict[str, HandSummary]
    ) -> MarkerArray:
        """Markers for both hands.

        Args:
            stamp_ns: header stamp (the window's last frame).
            frames: ``{"left": (C,), "right": (C,)}`` the window's last frame per hand.
            summaries: ``{"left": HandSummary, "right": HandSummary}`` from the prediction.
        """
        stamp = ns_to_stamp(stamp_ns)
        out = MarkerArray()
        for hand, (taxels, regions, text) in self._markers.items():
            frame = np.asarray(frames[hand], dtype=np.float64)
            if frame.shape != (self.layout.num_taxels,):
                raise ValueError(
                    f"HandMarkers.build: {hand} frame has shape {frame.shape}, expected ({self.layout.num_taxels},)"
                )
            taxel_rgb = intensity_colours(frame / float(self.style.intensity_full_scale))
            region_rgb = intensity_colours(self.region_intensity(frame))
            for colour, rgb in zip(taxels.colors, taxel_rgb, strict=True):
                colour.r, colour.g, colour.b = float(rgb[0]), float(rgb[1]), float(rgb[2])
            for colour, rgb in zip(regions.colors, region_rgb, strict=True):
                colour.r, colour.g, colour.b = float(rgb[0]), float(rgb[1]), float(rgb[2])
            s = summaries[hand]
            text.text = f"{hand}: {s.phase} {s.phase_prob:.2f} | contact {s.contact_prob:.2f}"
            for m in (taxels, regions, text):
                m.header.stamp = stamp
            out.markers.extend((taxels, regions, text))
        return out
