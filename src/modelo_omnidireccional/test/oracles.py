"""The plain forms the tests check the production code against, each written once: textbook
versions of what production computes in a faster or more specialised way. Production never
imports this module."""
from __future__ import annotations

import numpy as np


def positive_definite_cholesky(P) -> bool:
    """P is positive definite and finite, by numpy's Cholesky (the general test)."""
    # numpy's Cholesky does not refuse every NaN/inf entry: check them first.
    if not np.isfinite(P).all():
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True
