"""The one numba decorator all compiled numerics use.

``error_model="numpy"``: a float division by zero gives inf/nan as in numpy instead of raising
ZeroDivisionError; the kernels check for non-finite values where it matters, and the per-division
exception path would otherwise cost time in every sample. ``cache=True`` keeps compiled code
between runs (in __pycache__).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba as nb

F = TypeVar("F", bound=Callable[..., Any])


def jit(fn: F) -> F:
    """Compile ``fn`` in nopython mode with the project's settings."""
    return cast(F, nb.njit(cache=True, error_model="numpy")(fn))
