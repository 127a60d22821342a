"""Bounds a scenario's stored values must keep, checked by the converters (a scenario outside is skipped, named)
and by `validate` (SCHEMA.md, "Bounds").

Coordinates are stored in float32 after the scenario's float64 origin is subtracted. float32 keeps centimetres
up to 2^24 cm ≈ 168 km from the origin, and a motion-forecasting scene spans a few hundred metres, so a stored
position or map point farther than MAX_ABS_COORDINATE_M from its origin is a broken source row (a 1e30 m position
passed conversion once and made every weight of a pre-training run NaN), not data.
"""

from __future__ import annotations

MAX_ABS_COORDINATE_M = 100_000.0  # |x|, |y|, |z| of every stored position and map point, metres from the origin
