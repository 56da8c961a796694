"""ACT: the Action Chunking Transformer policy (extra [act]: torch).

Importing this package needs nothing beyond the base install; the names
below load their torch modules on first use, and without torch that use
fails with a one-line hint (``pip install 'squeezelab[act]'``).

* :class:`~squeezelab.agents.act.policy.ACTAgent` -- the agent ``act``
  (a checkpoint behind ``reset``/``act``);
* training (``squeezelab train``) is not part of the agent: it lives in
  :mod:`squeezelab.training.act` and :mod:`squeezelab.training.data`;
* :class:`~squeezelab.agents.act.model.ACT` -- the model;
  :class:`~squeezelab.agents.act.resnet.ResNet18` -- its backbone.

See docs/act.md.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "ACTAgent": "policy", "TemporalEnsembler": "policy", "SpecMismatch": "policy",
    "ACT": "model", "ModelSpec": "model", "act_loss": "model",
    "ResNet18": "resnet", "FrozenBatchNorm2d": "resnet",
    "load_checkpoint": "checkpoint", "save_checkpoint": "checkpoint", "CheckpointError": "checkpoint",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    mod = importlib.import_module(f"{__name__}.{module}")   # raises the one-line hint without torch
    return getattr(mod, name)
