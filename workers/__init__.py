"""workers: generation jobs cut into deterministic shards and run on Ray (docs/datasets_and_entropy.md)."""
