"""How a continuous recording is cut into cases: the rule the converter, the tests and the benches share.

A recording spans frames first..last of its track files. Case k covers the frames [s_k, s_k + history + future)
with s_k = first + k * stride, for every k whose case lies wholly inside the recording; its current step is its
history-th frame. So a recording of F frames gives floor((F - history - future) / stride) + 1 cases when
F >= history + future, none otherwise. Defaults: the benchmark's 1 s history + 3 s future at 10 Hz (10 + 30
frames) and a stride of 20 frames (2 s), the segment spacing of the dataset's own segmentation tool
(interaction-dataset `segment_data.py`: 40-frame blocks starting 20 frames apart): half-overlapping cases, so every
moment of a recording is in two cases, once in each half.
"""

from __future__ import annotations

DEFAULT_HISTORY_STEPS = 10
DEFAULT_FUTURE_STEPS = 30
DEFAULT_STRIDE_STEPS = 20


def check_slicing(history_steps: int, future_steps: int, stride_steps: int) -> None:
    """Refuse options that cut no case (ValueError naming the flag)."""
    for flag, value, least in (("--history-steps", history_steps, 1), ("--future-steps", future_steps, 0),
                               ("--stride-steps", stride_steps, 1)):
        if value < least:
            raise ValueError(f"{flag} must be at least {least}, got {value}")


def case_starts(first_frame: int, last_frame: int, length: int, stride: int) -> list[int]:
    """First frames of the cases of a recording spanning frames first..last (inclusive)."""
    if length < 1 or stride < 1:
        raise ValueError(f"case length and stride must be >= 1 frame, got {length} and {stride}")
    return list(range(first_frame, last_frame - length + 2, stride))


def case_count(num_frames: int, length: int, stride: int) -> int:
    """How many cases a recording of `num_frames` frames gives (module doc)."""
    return 0 if num_frames < length else (num_frames - length) // stride + 1
