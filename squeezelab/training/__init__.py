"""Training learned policies from recorded trials (not an agent: the trained policy is).

* :mod:`squeezelab.training.data` -- trials -> ACT chunks, split, statistics,
  image cache, sampler, the background batch loader;
* :mod:`squeezelab.training.act` -- the ACT training loop (``squeezelab train``;
  one process or DDP under ``torchrun``).

The policy itself -- model, backbone, checkpoints, inference runtimes and the
``act`` agent -- stays in :mod:`squeezelab.agents.act`.  Both modules need
the ``[act]`` extra (torch); importing this package does not.
"""
