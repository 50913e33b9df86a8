"""What archives' observation, action and label values may be: real numbers, and labels that say
success, failure or unknown -- refused otherwise, never guessed (numpy keeps a complex number's real
part with a warning; ``bool("False")`` is True)."""
from __future__ import annotations

import math

import numpy as np

from .errors import InvalidInput

REAL_KINDS = "biuf"  # bool, signed, unsigned, float
_TRUE, _FALSE, _UNKNOWN = ("1", "true", "success"), ("0", "false", "failure", "failed"), ("-1", "", "unknown", "none")


def check_real(dtype: np.dtype, where: str) -> None:
    """Refuse complex, record (compound), string and object values before they are cast to float32."""
    dtype = np.dtype(dtype)
    if dtype.kind not in REAL_KINDS:
        raise InvalidInput(f"{where} holds values of dtype {dtype}; observations and actions must be real numbers")


def success_label(value: object, where: str) -> bool | None:
    """A stored success label: True/1, False/0, unknown (-1, NaN, None, "unknown"); the same rules for
    numbers as QoQ's zarr stores (``meta/success``), strings read case-insensitively; anything else refused."""
    v = value
    if isinstance(v, np.ndarray):
        if v.size != 1:
            raise InvalidInput(f"{where}: a success label is one value, got an array of shape {v.shape}")
        v = v.reshape(-1)[0]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    if v is None:
        return None
    if isinstance(v, str):
        s = v.strip().lower()
        for label, words in ((True, _TRUE), (False, _FALSE), (None, _UNKNOWN)):
            if s in words:
                return label
    elif isinstance(v, (bool, int, float)):
        f = float(v)
        if math.isnan(f) or f < 0:
            return None
        if f in (0.0, 1.0):
            return f == 1.0
    raise InvalidInput(f"{where}: success label {v!r} is not 1/true (success), 0/false (failure) or "
                       "-1/unknown")


LARGE = 1e6  # obs/action values from this size on can overflow a loss's float32 arithmetic


def peak(*arrays: np.ndarray) -> float:
    """The largest absolute value in ``arrays`` (0 for none): below :data:`LARGE`, a gradient that is not
    finite is the policy's loss's doing, not the data's."""
    return float(max((np.abs(a).max(initial=0.0) for a in arrays), default=0.0))
