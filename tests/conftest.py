import os

import torch

# The suite's many small batched ops run fastest, and without OpenMP contention, on one thread.
torch.set_num_threads(1)
os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.dirname(__file__), "..", ".cache", "warp"))
