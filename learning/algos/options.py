"""How an algorithm's options dataclass declares its fields: a default and closed bounds, once.

Each algorithm module defines its options with ``bounded`` fields (and a docstring per
field); the API's request schema (``app.schemas.training``) is built from those fields, so a
POST is refused with the same bounds that the learning core enforces. (``bounded`` and
``check_bounds`` live in ``learning.checks``, shared with the training and family configs.)
"""

from __future__ import annotations

from learning.checks import bounded, check_bounds

__all__ = ["bounded", "check_bounds"]
