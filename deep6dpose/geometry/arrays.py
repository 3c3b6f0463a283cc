"""Array types in and out: the decorator that lets the geometry's torch functions take numpy arrays, lists
and scalars as well (computed in float64, returned as numpy).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, TypeVar

import numpy as np
import torch


F = TypeVar("F", bound=Callable[..., Any])


def _is_number(a: Any) -> bool:
    """A Python or numpy real scalar (bools are flags, not numbers)."""
    return isinstance(a, (int, float, np.integer, np.floating)) and not isinstance(a, (bool, np.bool_))


def _numpy_in_numpy_out(fn: F) -> F:
    """Let a torch function take numpy arrays, lists and Python scalars as well as tensors.

    Without a tensor among the arguments, every array-like argument (numpy array, list, tuple, scalar) becomes a
    float64 tensor and the result comes back as numpy. With one, the scalars and array-likes become tensors of the
    first floating tensor's dtype and device (so ``recover_translation(uv, 1000.0, K)`` works in both worlds).
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        values = list(args) + list(kwargs.values())
        tensors = [a for a in values if isinstance(a, torch.Tensor)]
        array_like = lambda a: isinstance(a, (np.ndarray, list, tuple)) or _is_number(a)
        # a read-only array (a Camera's K) is copied: torch does not wrap one without a warning
        f64 = lambda a: x if (x := np.asarray(a, dtype=np.float64)).flags.writeable else x.copy()
        if tensors:
            if not any(array_like(a) for a in values):
                return fn(*args, **kwargs)
            ref = next((t for t in tensors if t.is_floating_point()), tensors[0])
            dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
            conv = lambda a: torch.as_tensor(f64(a), dtype=dtype, device=ref.device) \
                if array_like(a) else a
            return fn(*[conv(a) for a in args], **{k: conv(v) for k, v in kwargs.items()})
        conv = lambda a: torch.as_tensor(f64(a)) if array_like(a) else a
        out = fn(*[conv(a) for a in args], **{k: conv(v) for k, v in kwargs.items()})
        return out.numpy() if isinstance(out, torch.Tensor) else out

    return wrapper  # type: ignore[return-value]
