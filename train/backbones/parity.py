"""`--model-option parity=official|project`: one switch for every documented deviation of a family.

`project` (the default) is this project's behaviour: the deviations docs/reproduce.md lists per family (angles
through cos/sin instead of raw values that jump at ±π, guards against zero-length vectors, causal agent sets, ...)
are there because they make a model invariant or causal. `official` turns every one of them off at once, so that a
user can reproduce a paper's numbers, load the official checkpoints (their parameter shapes then equal the
official ones) and the golden tests run the real switch. A rule that would read the future (a query mask built
from future labels) stays causal under both; each family says which.
"""

from __future__ import annotations

PARITY_MODES = ("project", "official")
DEFAULT_PARITY = PARITY_MODES[0]


def check_parity(value: str, family: str) -> str:
    """`value` if it is a parity mode, else a ValueError that names the family and the modes."""
    if value not in PARITY_MODES:
        raise ValueError(f"{family}: parity must be one of {', '.join(PARITY_MODES)}, got {value!r}")
    return value
