"""trainer: the goal-conditioned diffusion policy, its training loop and local evaluation (docs/trainer.md)."""
