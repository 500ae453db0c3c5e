"""LPIPS perceptual distance (Zhang et al. 2018) for the tokenizer loss (paper `eq:tok`) and reports.

Wraps the `lpips` package's AlexNet variant (v0.1). Its learned linear calibration layers ship
inside the package; its AlexNet trunk needs torchvision's ImageNet weights
(`alexnet-owt-7be5be79.pth`), which cannot be downloaded here. So:

- the trunk is *pretrained* iff that file is already in the torch hub cache
  (`torch.hub.get_dir()/checkpoints/`), loaded with `weights_only=True`;
- otherwise the trunk is *randomly initialised* — from a fixed seed, so the "random LPIPS" is one
  well-defined function across runs and resumes — and a warning is issued.

`lpips.LPIPS` is always built with `pnet_rand=True`, so it never reaches torchvision's
download path; network access is impossible by construction. `LPIPS.backbone` is
`'pretrained'` or `'random'` and must be recorded with any number it produced (DESIGN §8).

Inputs are float images in [0, 1], channels last `(..., H, W, 3)`; output is one distance per
image `(...)`. The module is frozen (no parameters require grad) but differentiable w.r.t. inputs.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from pathlib import Path
from typing import Literal

import torch
from torch import nn

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"  # torchvision AlexNet_Weights.IMAGENET1K_V1
RANDOM_TRUNK_SEED = 0


def alexnet_weights_path() -> Path | None:
    """The torchvision AlexNet ImageNet weights in the torch hub cache, if present."""
    path = Path(torch.hub.get_dir()) / "checkpoints" / ALEXNET_FILE
    return path if path.is_file() else None


class LPIPS(nn.Module):
    """Frozen LPIPS-AlexNet. `backbone`: 'auto' (pretrained if cached, else random), or force one."""

    def __init__(self, backbone: Literal["auto", "pretrained", "random"] = "auto"):
        super().__init__()
        import lpips

        weights = alexnet_weights_path()
        if backbone == "pretrained" and weights is None:
            raise FileNotFoundError(
                f"LPIPS backbone 'pretrained' needs {ALEXNET_FILE} in {torch.hub.get_dir()}/checkpoints")
        use_pretrained = weights is not None and backbone != "random"
        # Seeded construction: a random trunk is the same function in every process.
        with torch.random.fork_rng(devices=[]), warnings.catch_warnings(), \
                contextlib.redirect_stdout(io.StringIO()):
            torch.manual_seed(RANDOM_TRUNK_SEED)
            warnings.simplefilter("ignore")  # torchvision's `pretrained=` deprecation notice
            self.net = lpips.LPIPS(net="alex", version="0.1", pretrained=True, pnet_rand=True,
                                   verbose=False)
        if use_pretrained:
            _load_alexnet_trunk(self.net.net, weights)
        elif backbone == "auto":
            warnings.warn(
                f"LPIPS: torchvision AlexNet weights ({ALEXNET_FILE}) are not in the torch hub cache; "
                "using a randomly initialised trunk (seeded). Record lpips_backbone='random' with results.",
                stacklevel=2)
        self.backbone: Literal["pretrained", "random"] = "pretrained" if use_pretrained else "random"
        self.net.eval()
        for p in self.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True) -> "LPIPS":
        return super().train(False)  # always eval: the package's linear layers carry dropout

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Distance between images `x`, `y` in [0, 1] of shape (..., H, W, 3) → (...)."""
        assert x.shape == y.shape and x.shape[-1] == 3, f"expected (..., H, W, 3) pairs, got {x.shape}, {y.shape}"
        lead = x.shape[:-3]
        to_nchw = lambda a: a.reshape(-1, *a.shape[-3:]).permute(0, 3, 1, 2).float() * 2 - 1  # lpips wants [-1, 1]
        d = self.net(to_nchw(x), to_nchw(y))  # (N, 1, 1, 1)
        return d.reshape(lead)


def _load_alexnet_trunk(trunk: nn.Module, path: Path) -> None:
    """Copy torchvision AlexNet `features.*` weights into lpips' sliced trunk (slice_k.<index>)."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    feats = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
    loaded = 0
    for slice_name, block in trunk.named_children():
        for idx, module in block.named_children():
            sub = {k.split(".", 1)[1]: v for k, v in feats.items() if k.split(".", 1)[0] == idx}
            if sub:
                module.load_state_dict(sub)
                loaded += len(sub)
    if loaded != len(feats):
        raise RuntimeError(f"{path}: loaded {loaded} of {len(feats)} AlexNet feature tensors")
