"""Action spaces and the action encoder of the dynamics model (paper §3.2 "Architecture").

An action space is a tuple of named components, each categorical (one index in [0, n)), binary
(n independent bits) or continuous (n real values). Registered spaces (`ACTION_SPACES`, the values
of `DynamicsConfig.action_space`):

- `crafter`: one categorical with 17 classes (Crafter's discrete actions).
- `keyboard_mouse`: 23 binary keys + one 121-way categorical mouse (11 × 11 foveated bins), the
  paper's Minecraft space (§4 "We represent keyboard actions as 23 binary distributions and mouse
  actions as a categorical with 121 classes").
- `continuous7`: one 7-dimensional continuous component (a robot's relative end-effector action,
  like the paper's SOAR data); it exercises the linear-projection path.

Action values. A space with one component takes a tensor; a space with several takes a dict
`{component name: tensor}`. Shapes with leading dims L (e.g. (B, T) or (B,)): categorical L int64,
binary L × n in {0, 1} (bool or int), continuous L × n float.

Encoding. Each component is encoded separately into S_a tokens — categorical and binary by
embedding lookup (a binary component has one 2-row table per bit, summed over bits), continuous
by a linear projection — and the components are summed together with a learned embedding.
Steps without a label (`action_mask` False) get only the learned embedding, so unlabeled video
trains the same network (§3.2 "When training unlabeled videos, only the learned embedding is used").
Values at unlabeled steps are ignored and may be anything (they are not validated).

Which frame an action belongs to: the action stored at step t is the one that *led to* frame t
(Crafter's recorder layout: `action[0]` is a placeholder for the reset frame). It enters the token
block of frame t, so frame t is predicted from frames < t and the action taken just before it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Union

import torch
from torch import Tensor, nn

ActionValue = Union[Tensor, dict]


@dataclass(frozen=True)
class Component:
    name: str
    kind: Literal["categorical", "binary", "continuous"]
    size: int  # classes (categorical) or dimensions (binary, continuous)


@dataclass(frozen=True)
class ActionSpace:
    name: str
    components: tuple[Component, ...]

    def normalize(self, action: ActionValue) -> dict[str, Tensor]:
        """A single-component tensor or a dict → dict by component name (key set checked)."""
        if isinstance(action, dict):
            names = {c.name for c in self.components}
            if set(action) != names:
                raise ValueError(f"action space {self.name!r} has components {sorted(names)}, "
                                 f"got {sorted(action)}")
            return dict(action)
        if len(self.components) != 1:
            raise ValueError(f"action space {self.name!r} has components "
                             f"{[c.name for c in self.components]}; pass a dict of them")
        return {self.components[0].name: action}

    def lead_shape(self, action: dict[str, Tensor]) -> tuple[int, ...]:
        """The leading dims L shared by all components (checks each component's trailing shape)."""
        shapes = []
        for c in self.components:
            v = action[c.name]
            if c.kind == "categorical":
                shapes.append(tuple(v.shape))
            else:
                if v.ndim < 1 or v.shape[-1] != c.size:
                    raise ValueError(f"action component {self.name}.{c.name} ({c.kind}) must end with "
                                     f"dim {c.size}, got shape {tuple(v.shape)}")
                shapes.append(tuple(v.shape[:-1]))
        if len(set(shapes)) != 1:
            raise ValueError(f"action components of {self.name!r} disagree in leading shape: {shapes}")
        return shapes[0]

    def validate(self, action: dict[str, Tensor], mask: Tensor) -> None:
        """Raise a ValueError naming the first labeled value outside the space."""
        for c in self.components:
            v = action[c.name]
            m = mask if c.kind == "categorical" else mask[..., None].expand(v.shape)
            if c.kind == "continuous":
                if v.is_floating_point() and bool((~torch.isfinite(v) & m).any()):
                    raise ValueError(f"action component {self.name}.{c.name}: non-finite value")
                continue
            if v.is_floating_point():
                raise ValueError(f"action component {self.name}.{c.name} ({c.kind}) must be an integer "
                                 f"or bool tensor, got {v.dtype}")
            high = c.size if c.kind == "categorical" else 2
            bad = ((v < 0) | (v >= high)) & m
            if bool(bad.any()):
                value = int(v[bad][0])
                raise ValueError(f"action value {value} outside action space {self.name!r}: component "
                                 f"{c.name!r} ({c.kind}) takes values in [0, {high - 1}]")


ACTION_SPACES: dict[str, ActionSpace] = {
    "crafter": ActionSpace("crafter", (Component("action", "categorical", 17),)),
    "keyboard_mouse": ActionSpace("keyboard_mouse", (Component("keys", "binary", 23),
                                                     Component("mouse", "categorical", 121))),
    "continuous7": ActionSpace("continuous7", (Component("delta", "continuous", 7),)),
}


def get_action_space(name: str) -> ActionSpace:
    if name not in ACTION_SPACES:
        raise ValueError(f"unknown action space {name!r}; valid: {', '.join(ACTION_SPACES)}")
    return ACTION_SPACES[name]


class ActionEncoder(nn.Module):
    """Action values (leading dims L) + label mask L → tokens L × S_a × D."""

    def __init__(self, space: ActionSpace, tokens: int, width: int):
        super().__init__()
        if tokens < 1:
            raise ValueError(f"dynamics.action_tokens={tokens} must be ≥ 1")
        self.space, self.tokens, self.width = space, tokens, width
        out = tokens * width
        self.learned = nn.Parameter(torch.randn(tokens, width) * 0.02)
        enc = []
        for c in space.components:
            if c.kind == "categorical":
                enc.append(nn.Embedding(c.size, out))
            elif c.kind == "binary":
                enc.append(nn.Embedding(2 * c.size, out))  # row 2i + bit for key i
            else:
                enc.append(nn.Linear(c.size, out))
            if c.kind != "continuous":
                nn.init.normal_(enc[-1].weight, std=0.02)
        self.encoders = nn.ModuleList(enc)  # in component order (names like 'keys' clash with ModuleDict)

    def encoder(self, name: str) -> nn.Module:
        """The embedding / projection of component `name`."""
        return self.encoders[[c.name for c in self.space.components].index(name)]

    def forward(self, action: ActionValue | None, mask: Tensor | None, lead: tuple[int, ...]) -> Tensor:
        """`action` None (or an all-False mask) means unlabeled: only the learned embedding."""
        learned = self.learned.expand(*lead, self.tokens, self.width)
        if action is None:
            return learned
        values = self.space.normalize(action)
        shape = self.space.lead_shape(values)
        if shape != tuple(lead):
            raise ValueError(f"action leading shape {shape} does not match the frames' {tuple(lead)}")
        if mask is None:
            mask = torch.ones(lead, dtype=torch.bool, device=self.learned.device)
        assert tuple(mask.shape) == tuple(lead), f"action_mask {tuple(mask.shape)} must be {tuple(lead)}"
        mask = mask.bool()
        self.space.validate(values, mask)
        total = torch.zeros(*lead, self.tokens * self.width, device=self.learned.device,
                            dtype=self.learned.dtype)
        for c, encoder in zip(self.space.components, self.encoders):
            v = values[c.name]
            if c.kind == "categorical":
                idx = torch.where(mask, v.long(), torch.zeros_like(v, dtype=torch.long))
                emb = encoder(idx)
            elif c.kind == "binary":
                bits = torch.where(mask[..., None], v.long(), torch.zeros_like(v, dtype=torch.long))
                rows = 2 * torch.arange(c.size, device=bits.device) + bits
                emb = encoder(rows).sum(dim=-2)
            else:
                x = torch.where(mask[..., None], v.to(total.dtype), torch.zeros_like(v, dtype=total.dtype))
                emb = encoder(x)
            total = total + emb * mask[..., None].to(emb.dtype)
        return learned + total.view(*lead, self.tokens, self.width)


def step_action(space: ActionSpace, action, batch: int, device: torch.device | str = "cpu") -> ActionValue | None:
    """Turn a policy's action for one step into the (B, 1, ...) layout of `ActionEncoder`.

    Accepts None (unlabeled), a python int (single categorical space), a (B,)-leading tensor, or a
    dict of those per component."""
    if action is None:
        return None
    if isinstance(action, int) and not isinstance(action, bool):
        action = torch.full((batch,), action, dtype=torch.long)
    values = space.normalize(action)
    out = {}
    for c in space.components:
        v = torch.as_tensor(values[c.name], device=device)
        if c.kind == "categorical" and v.ndim == 0:
            v = v.expand(batch)
        if c.kind != "categorical" and v.ndim == 1:
            v = v.expand(batch, c.size)
        out[c.name] = v.unsqueeze(1)
    return out if len(space.components) > 1 else out[space.components[0].name]
