"""Held-out synthetic data: sequences from another seed stream than training ever uses.

Training sequences are <dataset>(n, seed); held-out ones use seed + HELDOUT_SEED_OFFSET, so
no trajectory (nor its noise) is shared between the two.
"""

from __future__ import annotations

HELDOUT_SEED_OFFSET = 1_000_003


def synthetic_heldout(num_sequences: int, seed: int, T: int, duration_s: float = 20.0) -> dict:
    """The seed-000 windows of the held-out sequences (with their ground truth trajectories)."""
    from edgevio.data.windows import seed000_dataset

    return seed000_dataset(num_sequences, seed + HELDOUT_SEED_OFFSET, duration_s=duration_s, T=T)
