"""Test-wide settings.

The suite runs many tiny batched ops; on a small shared CPU torch's intra-op thread pool
makes them several times slower (OpenMP contention), so the tests run single-threaded.
"""

import torch

torch.set_num_threads(1)
