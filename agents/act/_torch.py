"""The one place the ACT modules import PyTorch from.

Without torch installed, ``import squeezelab.agents.act`` still works (the
package's ``__init__`` imports nothing heavy); the first use of a torch module
fails with a one-line hint instead of a bare ``No module named 'torch'``.
"""

from __future__ import annotations

HINT = "the ACT policy needs PyTorch: pip install 'squeezelab[act]'"

try:
    import torch
    import torch.nn.functional as F
    from torch import nn
except ModuleNotFoundError as e:  # pragma: no cover - exercised in a subprocess test
    if e.name != "torch":
        raise
    raise ModuleNotFoundError(HINT, name="torch") from None

__all__ = ["torch", "nn", "F", "HINT"]
