"""Training batches as a pure function of the step: what lets loader workers prepare them ahead,
and a run resumed at any step draw the batches the uninterrupted run drew.

Batch k's windows and goals come from a generator seeded by (seed, rank, k). With loader workers
(torch's DataLoader, processes that prefetch batches while the network trains) the batches are
therefore the same as in-process, in the same order, and a resumed run needs no sampler state.
On CUDA the batches are put in pinned memory, so the copy to the GPU can overlap the step.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from trainer.data import Normalizer, WindowSampler
from trainer.mix import MixedSampler


class StepBatches(torch.utils.data.Dataset):
    """Item k: the normalised training batch of step k as (obs, actions, goal) CPU tensors."""

    def __init__(
        self,
        sampler: WindowSampler | MixedSampler,
        norm: Normalizer,
        size: int,
        seed: int,
        rank: int,
        steps: int,
        delta_power: float,
    ):
        self.sampler, self.norm, self.size = sampler, norm, size
        self.seed, self.rank, self.steps, self.delta_power = seed, rank, steps, delta_power

    def __len__(self) -> int:
        return self.steps

    def __getitem__(self, step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from trainer.train import make_batch  # the one definition of a training batch

        rng = np.random.default_rng([self.seed, self.rank, int(step)])
        b = make_batch(self.sampler, self.norm, rng, self.size, delta_power=self.delta_power)
        return b.obs, b.actions, b.goal


def batches(
    data: StepBatches, start: int, workers: int = 0, pin_memory: bool = False
) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The batches of steps start, start + 1, ... in order; `workers` processes prepare them
    ahead (0: in this process, when each is asked for)."""
    if workers == 0 and not pin_memory:
        return (data[k] for k in range(start, len(data)))
    loader = torch.utils.data.DataLoader(
        data,
        batch_size=None,  # an item is already a batch
        sampler=range(start, len(data)),
        num_workers=workers,
        pin_memory=pin_memory,
        prefetch_factor=4 if workers else None,
        # its own generator for the workers' base seed: torch would draw it from the global
        # random state, which the checkpoint saves (the batches do not use it)
        generator=torch.Generator(),
    )
    return iter(loader)
