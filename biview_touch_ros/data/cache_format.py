"""What a window cache is on disk: its files, their dtype / shape, the missing-value convention, :class:`WindowsError`.

Written by :mod:`biview_touch_ros.data.cache_writer`, read by :mod:`biview_touch_ros.data.cache_reader`;
the label names are those of :func:`biview_touch_ros.data.label_alignment.window_labels`.
T frames, C taxels, H horizons, N windows in all:

=====================  ===========  ==========================================================
file                   dtype/shape  meaning
=====================  ===========  ==========================================================
left.npy, right.npy    f4 (N,T,C)   raw taxel windows, oldest frame first
end_stamp_ns.npy       i8 (N,)      stamp of each window's last paired frame (ns)
frame_end.npy          i8 (N,)      index of that frame among the session's paired frames
session.npy            i4 (N,)      row of ``meta.json`` ``sessions``
task.npy ...split.npy  i4 (N,)      rows of ``meta.json`` ``tables`` (task, participant, split)
phase_{left,right}     i1 (N,)      phase class (labels.PHASE_CLASSES) or -1
contact_{left,right}   i1 (N,)      contact 0/1 or -1
transition_{l,r}       i1 (N,H)     future contact transition per horizon: 0/1, -1 unknown
wrist.npy              i1 (N,)      wrist motion class (labels.WRIST_CLASSES) or -1
force_{left,right}     f4 (N,)      force target (N) or -1.0
meta.json                           config, layout fingerprint, sessions, label stats, sources
=====================  ===========  ==========================================================
"""

from __future__ import annotations

from typing import Any

import numpy as np

CACHE_FORMAT = "biview_touch_window_cache"
CACHE_VERSION = 1
META_FILE = "meta.json"
MISSING = -1
HANDS = ("left", "right")
UNKNOWN_FIELD = "unknown"
UNASSIGNED_SPLIT = "unassigned"
SESSION_FIELDS = ("task", "participant", "split")
LABEL_ARRAYS = ("phase_left", "phase_right", "contact_left", "contact_right", "transition_left",
                "transition_right", "wrist", "force_left", "force_right")
ID_ARRAYS = ("session", "task", "participant", "split")


class WindowsError(ValueError):
    """Bad bag set, session or window cache (the message says what, where and what was expected).

    A malformed ``config/windows.yaml`` is a :class:`~biview_touch_ros.core.schema.ConfigError`.
    """


def array_specs(T: int, C: int, H: int) -> dict[str, tuple[Any, tuple[int, ...]]]:
    """Every array of a cache: name -> (dtype, shape of one window's row), in file order (see the table)."""
    return {
        "left": (np.float32, (T, C)), "right": (np.float32, (T, C)),
        "end_stamp_ns": (np.int64, ()), "frame_end": (np.int64, ()),
        **{k: (np.int32, ()) for k in ID_ARRAYS},
        "phase_left": (np.int8, ()), "phase_right": (np.int8, ()),
        "contact_left": (np.int8, ()), "contact_right": (np.int8, ()),
        "transition_left": (np.int8, (H,)), "transition_right": (np.int8, (H,)),
        "wrist": (np.int8, ()), "force_left": (np.float32, ()), "force_right": (np.float32, ()),
    }
