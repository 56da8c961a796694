"""ACT: the Action Chunking Transformer policy (extra [act])."""
