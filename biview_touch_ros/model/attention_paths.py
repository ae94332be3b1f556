"""The paths compiled fp32 attention over short keys may take (no torch import: the bench settings
validate ``bench --train`` candidates' ``compiled_attention`` with it; :mod:`biview_touch_ros.model.attention`
implements and selects them)."""

from __future__ import annotations

#: ``elementwise``: inductor-fused broadcast products and sums (the default); ``sdpa``: the ATen kernel.
COMPILED_ATTENTION = ("elementwise", "sdpa")
