"""Stand-ins shared by tests (imported as `fakes`: pytest puts tests/ on the path)."""

import numpy as np
import torch


class PooledFeatures:
    """Stand-in for the I3D in the planted-regression tests: 8×8 average-pooled clips through a fixed
    random projection to 64 features (same FVD/KVD code downstream)."""

    extractor_id = "test:pooled-projection"

    def __init__(self):
        g = torch.Generator().manual_seed(0)
        self.model = torch.nn.Linear(16 * 3 * 8 * 8, 64, bias=False)
        with torch.no_grad():
            self.model.weight.copy_(torch.randn(64, 16 * 3 * 8 * 8, generator=g) / 40)

    def __call__(self, clips):
        x = torch.from_numpy(np.ascontiguousarray(clips)).float() / 255.0  # (N, 16, h, w, 3)
        N, T = x.shape[:2]
        x = torch.nn.functional.avg_pool2d(x.reshape(N * T, *x.shape[2:]).permute(0, 3, 1, 2), 8)
        with torch.no_grad():
            return self.model(x.reshape(N, -1)).double().numpy()
