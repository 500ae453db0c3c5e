"""Agent training: Phase 2 `train_agent` (BC + reward + dynamics) and Phase 3 `train_imagine`
(imagination RL with PMPO); paper §3.3, §4.1 "Implementation". CLI: `dreamer4 train agent`,
`dreamer4 train imagine`.

Phase 2 (`train_agent`). `agent.world_model=true` (WM+BC): the pretrained dynamics model gains an
agent slot and heads (`dreamer4.agent.heads.AgentModel`) and is finetuned on the paper's mixture —
`agent.relevant_frac` (50%) of every batch drawn around a task event, the rest uniform. One
student pass per batch, on the pretraining objective's noisy inputs (per-frame τ, d), gives both
the world model's prediction and the agent features:
    dynamics  the configured objective (`dreamer4.objectives`), only on the uniform items
              (`frame_mask`), "to avoid optimistic generations";
    bc        MTP −ln π(a_{t+n} | h_t), n = 1 … L, only on the relevant items (labelled actions);
    reward    MTP symexp-twohot −ln p(r_{t+n} | h_t), n = 0 … L−1, on `agent.reward_items`;
    continuation  (`agent.continuation`) Bernoulli −ln p(continues_t | h_t) against the recorded
              deaths (`terminal`), on every item with temporal context, extra-source items included;
each divided by its running RMS (as in pretraining) and weighted by `agent.*_scale`; which items
each term sees is `loss_items` (tested). The reward target is the loader's `task_reward` (+1 where
the item's task event fires). `agent.extra_source` appends `agent.extra_items` windows of a
labelled extra dataset (weaker players, for their deaths) to every batch; only the continuation
term sees them.
`agent.world_model=false` (BC): the same network randomly initialised, clean inputs (τ = 1, d = d_min),
BC + reward only — "behavioural cloning from scratch" (with `agent.relevant_frac=1`: only the
relevant subset, as the paper's BC rows). `agent.task_input=none` gives the no-task variants.

Phase 3 (`train_imagine`). From a Phase 2 checkpoint: everything frozen except the policy and
value heads; a frozen copy of the policy head is the PMPO prior. Every update draws
`imagine.batch_size` dataset contexts of `imagine.context` frames (a mixture with
`imagine.relevant_frac`), imagines `imagine.horizon` frames from each (one rollout per context,
`dreamer4.agent.imagination.rollout`), and applies `imagination_loss` (PMPO + twohot value loss,
in nats, not normalised: the paper notes the terms share one scale).

Inputs are tokenizer latents: from a latent cache (`latents_dir`, the layout of
`dreamer4.train.dynamics.latent_file`) when given, else encoded on the fly by the frozen tokenizer
(`LatentBatches`; a window's first frame then has no tokenizer past, unlike a whole-episode cache).

Run folders (`runs/<profile>/agent`, `runs/<profile>/imagine` by default): config.yaml,
metrics.jsonl, checkpoints/last.pt (the `AgentModel` weights; resumable), results.json.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import statistics
import time
import warnings
from pathlib import Path

import torch

from dreamer4.agent import losses as L
from dreamer4.agent.heads import AgentModel, load_agent, num_params
from dreamer4.agent.imagination import fit_value, imagination_loss, rollout
from dreamer4.agent.policy import observation_signal
from dreamer4.config import Config
from dreamer4.errors import ConfigError
from dreamer4.records import run_record
from dreamer4.data.episodes import DatasetError
from dreamer4.objectives import corrupt, dynamics_loss
from dreamer4.tokenizer import Tokenizer
from dreamer4.train.distributed import is_main
from dreamer4.train.logging import RunDir, read_metrics
from dreamer4.train.loop import RunningRMS, resolve_device, train_loop, weighted_sum
from dreamer4.train.checkpoint import CheckpointError
from dreamer4.train.tokenizer import BatchStream


# --------------------------------------------------------------------------- inputs


def default_paths(cfg: Config) -> dict[str, Path]:
    runs = cfg.path(cfg.runs_dir)
    return {"tokenizer": runs / "tokenizer", "dynamics": runs / "dynamics" / "checkpoints" / "last.pt",
            "agent": runs / "agent", "imagine": runs / "imagine", "latents": runs / "latents"}


def extra_latents_dir(cfg: Config, latents_dir: str | Path) -> Path:
    """The extra source's latent cache (`agent.extra_source`): beside the main cache `latents_dir`, by
    the same tokenizer."""
    return Path(f"{latents_dir}-extra-{cfg.agent.extra_source}")


def load_tokenizer(cfg: Config, run_dir: str | Path, device: torch.device | str = "cpu") -> Tokenizer:
    """The frozen tokenizer of a tokenizer run folder (`dreamer4.train.encode.load_tokenizer`: its
    stored config must equal `cfg.tokenizer`)."""
    from dreamer4.train.encode import load_tokenizer as load

    return load(run_dir, cfg, device)[0].requires_grad_(False)


class LatentBatches:
    """Random-access batches `fn(i)` of a `SequenceLoader` with `z` (B, T, N_b, D_b) float latents,
    encoded by a frozen tokenizer (fp32, no grad) unless the loader already provides them."""

    def __init__(self, loader, tokenizer: Tokenizer | None, device: torch.device | str = "cpu"):
        self.loader, self.tokenizer, self.device = loader, tokenizer, torch.device(device)

    def encode(self, batch: dict) -> dict:
        if "z" not in batch:
            if self.tokenizer is None:
                raise ValueError("batches carry pixels but no tokenizer was given to encode them")
            with torch.no_grad():
                batch["z"] = self.tokenizer.encode(batch.pop("image").to(self.device)).float()
        return batch

    def __call__(self, index: int) -> dict:
        return self.encode(self.loader.batch(index))


def make_loader(cfg: Config, loader_cfg, split: str, data_dir: Path, latents_dir: Path | None):
    """A latent-cache loader (`dreamer4.train.dynamics.latent_loader`) or, without a cache, a pixel
    `SequenceLoader`."""
    from dreamer4.data.loader import SequenceLoader
    from dreamer4.train.dynamics import latent_loader

    if latents_dir is not None:
        shape = (cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim)
        return latent_loader(data_dir, latents_dir, loader_cfg, split, shape)
    return SequenceLoader(data_dir, loader_cfg, split)


def concat_batches(a: dict, b: dict) -> dict:
    """Two batch dicts of the same T stacked along B (dict-valued actions per component), with
    `extra` (B,) marking b's items: the extra source's windows after the main batch's."""
    def cat(x, y):
        if isinstance(x, dict):
            return {k: cat(x[k], y[k]) for k in x}
        return torch.cat([x, y.to(x.device)], dim=0)

    shared = [k for k in a if k in b and k != "extra"]
    out = {k: cat(a[k], b[k]) for k in shared}
    Ba, Bb = a["relevant"].shape[0], b["relevant"].shape[0]
    out["extra"] = torch.cat([torch.zeros(Ba, dtype=torch.bool), torch.ones(Bb, dtype=torch.bool)]).to(a["relevant"].device)
    return out


class WithExtra:
    """Random-access batches `fn(i)`: the main batch i with the extra source's batch i appended."""

    def __init__(self, main, extra):
        self.main, self.extra = main, extra

    def __call__(self, index: int) -> dict:
        return concat_batches(self.main(index), self.extra(index))


def extra_loader_config(cfg: Config, loader_cfg):
    """The extra source's sampler: uniform windows, or with `agent.extra_end_frac` that share of them
    ending at an episode's last frame (its deaths then come importance-weighted through `coverage`, so the
    head is still not taught an inflated rate), `agent.extra_items` per batch, the main loader's length
    schedule (same T at every index), its own stream."""
    return dataclasses.replace(loader_cfg, batch_size=cfg.agent.extra_items, relevant_frac=0.0, single_image_frac=0.0,
                               end_frac=cfg.agent.extra_end_frac, seed=loader_cfg.seed + 1)


def check_terminations(cfg: Config, data_dir: Path, extra_dir: Path | None) -> dict | None:
    """Termination statistics of the training data (`dreamer4.data.terminations`); with
    `agent.continuation` an episode set without a single death is an error (the head would learn
    "never ends")."""
    if not cfg.agent.continuation:
        return None
    from dreamer4.data.terminations import describe, termination_stats

    stats = {"data": termination_stats(data_dir)}
    if extra_dir is not None:
        stats["extra"] = termination_stats(extra_dir)
    if not any(st["train"]["deaths"] for st in stats.values()):
        where = str(data_dir) + (f" and {extra_dir}" if extra_dir is not None else "")
        raise DatasetError(f"agent.continuation=true but no train episode of {where} ends in death "
                           f"(done with discount 0), so the continuation head has nothing to learn; record "
                           f"deaths (agent.extra_source=random) or set agent.continuation=false")
    for name, st in stats.items():
        if is_main():
            print(f"terminations ({name}) {describe(st, 'train')}")
    return stats


def world_model_identity(dynamics_ckpt: str | Path) -> dict:
    """What an agent starts from: a label, the dynamics config hash and the sha256 of its weights. A
    bundle unpacked by the diamond harness carries its card's identity in `world_model.json` beside
    its `checkpoints/`; a training run's comes from its `results.json` and the checkpoint's bytes."""
    path = Path(dynamics_ckpt)
    run = path.parent.parent
    if (run / "world_model.json").is_file():
        return json.loads((run / "world_model.json").read_text())
    record = json.loads((run / "results.json").read_text()) if (run / "results.json").is_file() else {}
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"source": f"runs:{run}", "dynamics_config_hash": record.get("config_hash"), "dynamics_sha256": h.hexdigest()}


def _wm_key(wm: dict) -> tuple:
    return (wm.get("dynamics_config_hash"), wm.get("dynamics_sha256"))


def check_world_model(made_on: dict | None, expected: dict | None, what: str) -> None:
    """An agent made on one world model must not be used with another: a one-line `CheckpointError`.
    Nothing to compare (BC from scratch, or a record from before identities were kept) passes."""
    if not made_on or not expected or _wm_key(made_on) == _wm_key(expected):
        return

    def name(wm):
        return (f"{wm.get('source')} (dynamics config {wm.get('dynamics_config_hash')}, "
                f"sha256 {str(wm.get('dynamics_sha256'))[:12]}…)")

    raise CheckpointError(f"{what} was made on world model {name(made_on)}, but this run uses {name(expected)}; "
                          f"retrain it on this world model or select the other one (diamond.world_model)")


def agent_record(agent_ckpt: str | Path) -> dict:
    """The `results.json` of the run that wrote `<run>/checkpoints/last.pt` ({} when there is none)."""
    path = Path(agent_ckpt).parent.parent / "results.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def holdout_batch(cfg: Config, loader_cfg, data_dir: Path, latents_dir: Path | None, batches_fn) -> dict:
    """A fixed holdout batch (batch 0 of the holdout split): event windows where the holdout has
    any, uniform windows otherwise (a tiny holdout may hold no event)."""
    base = dataclasses.replace(loader_cfg, long_every=0, length_schedule="alternating", single_image_frac=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            loader = make_loader(cfg, dataclasses.replace(base, relevant_frac=1.0), "holdout", data_dir, latents_dir)
        except DatasetError:
            loader = make_loader(cfg, dataclasses.replace(base, relevant_frac=0.0), "holdout", data_dir, latents_dir)
    batch = batches_fn(loader.batch(0))
    del loader
    return batch


# --------------------------------------------------------------------------- Phase 2 terms


def to_device(value, device):
    """A tensor or a dict of tensors (multi-component actions) on `device`."""
    if isinstance(value, dict):
        return {k: v.to(device) for k, v in value.items()}
    return value.to(device)


def _mtp_action(space, action, distances, valid):
    """MTP targets of an action value (tensor or dict per component) and their mask."""
    values = space.normalize(action)
    out, mask = {}, None
    for c in space.components:
        t, m = L.mtp_targets(values[c.name], distances, valid)
        out[c.name], mask = t, m
    return (out if len(out) > 1 else out[space.components[0].name]), mask


def loss_items(batch: dict, cfg: Config, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Which items (B,) each Phase 2 loss sees — paper §4.1 "Data mixture": BC only on the relevant
    half, the dynamics loss only on the uniform half, reward modelling on the mixture
    (`agent.reward_items: all`); ours by default on the uniform half (`uniform`: the data's reward rate;
    docs/departures.md `reward_uniform_items`); `weighted` the whole mixture, importance-weighted to the
    uniform sampler's rates (`loader.mixture_weight`, in `agent_terms`), and `relevant` are A/Bs. The extra
    source (`batch["extra"]`) feeds the continuation head only. Single images (no temporal context) train
    only the dynamics loss."""
    B = batch["relevant"].shape[0]
    relevant = batch["relevant"].to(device).bool()
    single = batch["single_image"].to(device).bool()
    extra = batch["extra"].to(device).bool() if "extra" in batch else torch.zeros(B, dtype=torch.bool, device=device)
    main = ~extra
    reward = {"relevant": relevant, "all": ~single, "weighted": ~single,
              "uniform": ~relevant & ~single}[cfg.agent.reward_items]
    return {"bc": relevant & main,
            "reward": reward & main,
            "dynamics": ~relevant & main,
            "continuation": ~single}


def reward_target(batch: dict, cfg: Config) -> torch.Tensor:
    """What the reward head learns (B, T): the task reward, plus `agent.health_reward` per health point
    gained or lost where that departure is on."""
    reward = batch["task_reward"].float()
    if cfg.agent.health_reward:
        reward = reward + cfg.agent.health_reward * batch["health_change"].float()
    return reward


def agent_terms(model: AgentModel, h: torch.Tensor, batch: dict, cfg: Config) -> tuple[dict, dict]:
    """BC, reward (and continuation) terms of `eq:bcrm` on features h (B, T, F) for one batch."""
    heads, space = model.heads, model.space
    B, T = h.shape[:2]
    items = loss_items(batch, cfg, h.device)
    action = to_device(batch["action"], h.device)
    valid = batch["action_mask"].to(h.device).bool()
    targets, mask = _mtp_action(space, action, heads.policy.distances, valid)
    mask = mask & items["bc"][:, None, None]
    logits = heads.policy(h)  # (B, T, L, O)
    bc = L.mtp_nll(heads.policy.log_prob(logits, targets), mask)

    reward = reward_target(batch, cfg).to(h.device)
    r_targets, r_mask = L.mtp_targets(reward, heads.reward.distances)
    r_mask = r_mask & items["reward"][:, None, None]
    r_logits = heads.reward(h)  # (B, T, L, K)
    r_weight = None
    if cfg.agent.reward_items == "weighted":  # the mixture, weighted back to the uniform sampler's rates
        r_weight = batch["mixture_weight"].to(h.device).float()[:, None, None]
    reward_term = L.mtp_nll(-L.twohot_nll(r_logits, r_targets, heads.bins), r_mask, r_weight)
    terms = {"bc": bc, "reward": reward_term}

    metrics = {"bc_items": mask[:, :, 0].any(1).float().sum(), "reward_items": r_mask[:, :, 0].any(1).float().sum()}
    if heads.continuation is not None:
        terminal = batch["terminal"].to(h.device).bool()
        c_mask = items["continuation"][:, None].expand(B, T)
        c_logits = heads.continuation(h)  # (B, T): distance 0, frame t terminal ⇔ died on entering it
        weight = None
        if cfg.agent.continuation_weight == "step":  # every recorded step once (config comment)
            weight = T / batch["coverage"].to(h.device).float()
        terms["continuation"] = L.continuation_nll(c_logits, terminal, c_mask, weight)
        with torch.no_grad():
            metrics["terminal_frames"] = (terminal & c_mask).float().sum()
            metrics["term_rate_pred"] = L.masked_mean(1 - torch.sigmoid(c_logits.float()), c_mask)
    if len(space.components) == 1 and space.components[0].kind == "categorical":
        m1 = mask[:, :, 0]
        hit = (logits[:, :, 0].argmax(-1) == targets[:, :, 0]) & m1
        metrics["bc_acc"] = hit.float().sum() / m1.float().sum().clamp_min(1.0)
    with torch.no_grad():
        pred = L.twohot_decode(r_logits[:, :, 0], heads.bins)  # distance 0
        m0 = r_mask[:, :, 0]
        metrics["reward_mae"] = ((pred - r_targets[:, :, 0]).abs() * m0).sum() / m0.float().sum().clamp_min(1.0)
    return terms, {k: v.detach() for k, v in metrics.items()}


def phase2_scales(cfg: Config) -> dict[str, float]:
    scales = {"bc": cfg.agent.bc_scale, "reward": cfg.agent.reward_scale}
    if cfg.agent.world_model:
        scales["dynamics"] = cfg.agent.dynamics_scale
    if cfg.agent.continuation:
        scales["continuation"] = cfg.agent.continuation_scale
    return scales


def agent_forward(model: AgentModel, batch: dict, cfg: Config, device: torch.device,
                  generator: torch.Generator | None = None) -> tuple[dict, dict]:
    """All Phase 2 terms and metrics of one batch (one student pass; see the module docstring)."""
    z1 = batch["z"].to(device).float()
    B, T = z1.shape[:2]
    task = batch["task"].to(device)
    action = to_device(batch["action"], device)
    amask = batch["action_mask"].to(device)
    single = batch["single_image"].to(device)
    captured: dict[str, torch.Tensor] = {}

    def f(z, tau, d):
        out, h = model(z, tau, d, task, action, amask, single)
        if "h" not in captured:  # the first pass is the student's (teacher passes follow, no grad)
            captured["h"] = h
        return out.pred.float()

    terms, metrics = {}, {}
    if cfg.agent.world_model:
        uniform = loss_items(batch, cfg, device)["dynamics"][:, None].expand(B, T)
        out = dynamics_loss(f, z1, cfg.objective, generator=generator, frame_mask=uniform)
        terms["dynamics"] = out.terms["dynamics"]
        metrics.update(out.metrics)
    else:  # BC from scratch: clean inputs
        f(z1, torch.ones(B, T, device=device), torch.full((B, T), 1.0 / cfg.objective.k_max, device=device))
    agent, more = agent_terms(model, captured["h"].float(), batch, cfg)
    terms.update(agent)
    metrics.update(more)
    return terms, metrics


@torch.no_grad()
def evaluate_agent(model: AgentModel, holdout: dict, cfg: Config, device: torch.device) -> dict:
    """Holdout BC / reward terms at the acting input level τ_obs (fixed noise), and the dynamics
    objective with fixed (τ, d, noise) for the world-model variants."""
    g = torch.Generator(device=device).manual_seed(cfg.seed + 1)
    z1 = holdout["z"].to(device).float()
    B, T = z1.shape[:2]
    tau = torch.full((B, T), observation_signal(cfg), device=device)
    z = corrupt(z1, torch.randn(z1.shape, generator=g, device=device), tau)  # τ = 1: z1 itself
    d = torch.full((B, T), 1.0 / cfg.objective.k_max, device=device)
    _, h = model(z, tau, d, holdout["task"].to(device), to_device(holdout["action"], device),
                 holdout["action_mask"].to(device))
    # The reward NLL scores every holdout item, whichever items the head trains on: the holdout batch is
    # all event windows, which `reward_items: uniform` would leave empty (an NLL of 0 that means nothing).
    scored = dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, reward_items="all"))
    terms, metrics = agent_terms(model, h.float(), holdout, scored)
    result = {f"holdout_{k}": float(v) for k, v in {**terms, **metrics}.items()}
    if cfg.agent.world_model:
        batch = dict(holdout, relevant=torch.zeros(B, dtype=torch.bool))
        t, _ = agent_forward(model, batch, cfg, device, generator=g)
        result["holdout_dynamics"] = float(t["dynamics"])
    return result


# --------------------------------------------------------------------------- shared plumbing


def _setup(cfg: Config):
    device = resolve_device(cfg.train.device)
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(cfg.seed)
    return device


def _summary(run: RunDir, summary: dict) -> dict:
    train = read_metrics(run.metrics_path, "train")
    steps_s = [r["step_s"] for r in train if "step_s" in r]
    return {"steps": summary["step"], "train_time_s": summary["elapsed_s"], "stopped_by": summary["stopped_by"],
            "train_step_s": statistics.median(steps_s) if steps_s else None,
            "final": {k: v for k, v in summary["last_eval"].items() if k != "kind"},
            "final_train": summary["last_train"],
            "curve": [{k: e.get(k) for k in e if k != "kind"} for e in read_metrics(run.metrics_path, "eval")]}


def _inputs(cfg: Config, tokenizer_dir, latents_dir, device) -> tuple[Tokenizer | None, Path | None]:
    """Latent cache (given, or `<runs_dir>/latents` when it exists) or else the tokenizer to encode with."""
    latents = Path(latents_dir) if latents_dir is not None else default_paths(cfg)["latents"]
    if latents.is_dir():
        return None, latents
    if latents_dir is not None:
        raise FileNotFoundError(f"no latent cache at {str(latents)!r}; run `dreamer4 encode` first")
    return load_tokenizer(cfg, tokenizer_dir or default_paths(cfg)["tokenizer"], device), None


# --------------------------------------------------------------------------- Phase 2


def fit_agent(cfg: Config, run_dir: str | Path, batches, holdout: dict, dynamics_ckpt: str | Path | None = None,
              device: torch.device | None = None, extra_record: dict | None = None) -> dict:
    """Phase 2 on any resumable iterator of batch dicts with `z` (see `train_agent`); `extra_record`
    joins the run's results.json (the world model's identity, termination statistics)."""
    device = device or _setup(cfg)
    model = AgentModel.from_config(cfg)
    run = RunDir(run_dir, agent=True)
    if cfg.agent.world_model:
        if dynamics_ckpt is None:
            raise ConfigError("agent.world_model=true needs a pretrained dynamics checkpoint (dynamics_ckpt)")
        if not run.last_ckpt.exists():
            model.load_world_model(dynamics_ckpt)
    model.to(device)
    if cfg.train.compile:  # as `fit_dynamics`: the transformer's training forwards (Phase 3 streams eagerly)
        model.dynamics.compile_for_training()
    scales = phase2_scales(cfg)
    norm = RunningRMS(tuple(scales), rate=cfg.objective.loss_rms_rate).to(device)

    def step_fn(batch: dict) -> dict:
        terms, metrics = agent_forward(model, batch, cfg, device)
        loss = weighted_sum(norm(terms), scales)
        B, T = batch["z"].shape[:2]
        return {"loss": loss, **{k: v.detach() for k, v in terms.items()}, **metrics, "seq_len": T,
                "tokens": B * T * model.dynamics.tokens_per_frame}

    summary = train_loop(cfg, run, model, step_fn, batches, lambda: evaluate_agent(model, holdout, cfg, device),
                         extra_modules={"loss_norm": norm}, device=device, desc="agent")
    record = run_record(cfg, agent=True)
    record.update({"kind": "agent", "world_model": cfg.agent.world_model, "task_input": cfg.agent.task_input,
                   "params": num_params(model), "head_params": num_params(model.heads),
                   "init_from": str(dynamics_ckpt) if cfg.agent.world_model else None,
                   "loss_rms": norm.rms(), **(extra_record or {}), **_summary(run, summary)})
    run.finish(record)
    return record


def train_agent(cfg: Config, run_dir: str | Path | None = None, data_dir: str | Path | None = None,
                tokenizer_dir: str | Path | None = None, dynamics_ckpt: str | Path | None = None,
                latents_dir: str | Path | None = None) -> dict:
    """`dreamer4 train agent`: Phase 2 (BC + reward [+ dynamics]) on the dataset at `data_dir`.
    Inputs: the latent cache `latents_dir` (default `<runs_dir>/latents` if it exists), else frames
    encoded on the fly by the tokenizer of `tokenizer_dir` (default `<runs_dir>/tokenizer`)."""
    paths = default_paths(cfg)
    run_dir = Path(run_dir) if run_dir is not None else paths["agent"]
    data_dir = Path(data_dir) if data_dir is not None else cfg.path(cfg.data_dir)
    from dreamer4.agent.heads import task_names
    from dreamer4.data.terminations import extra_collect_command, extra_data_dir

    extra_dir = None
    if cfg.agent.extra_source != "none":
        extra_dir = Path(extra_data_dir(cfg))
        if not (extra_dir / "manifest.json").is_file():
            raise FileNotFoundError(f"no extra-source dataset at {str(extra_dir)!r} (agent.extra_source="
                                    f"{cfg.agent.extra_source}); record it with `{extra_collect_command(cfg)}`")
    dyn = None
    if cfg.agent.world_model:
        dyn = Path(dynamics_ckpt) if dynamics_ckpt is not None else paths["dynamics"]
        if not dyn.is_file():
            raise FileNotFoundError(f"no dynamics checkpoint at {str(dyn)!r}; run `dreamer4 train dynamics` first "
                                    f"(or agent.world_model=false for BC from scratch)")
    n_tasks = len(task_names(cfg.dynamics.action_space))
    if cfg.loader.tasks is not None and len(cfg.loader.tasks) > n_tasks:
        raise ConfigError(f"loader.tasks gives {len(cfg.loader.tasks)} task ids but the agent's task input knows "
                          f"{n_tasks} (heads.task_names for dynamics.action_space={cfg.dynamics.action_space})")
    terminations = check_terminations(cfg, data_dir, extra_dir)  # before anything slow is loaded
    device = _setup(cfg)
    lc = dataclasses.replace(cfg.loader, relevant_frac=cfg.agent.relevant_frac)
    if not cfg.agent.world_model:
        lc = dataclasses.replace(lc, single_image_frac=0.0)  # no dynamics loss: nothing uses single images
    tok, latents_dir = _inputs(cfg, tokenizer_dir, latents_dir, device)
    train = make_loader(cfg, lc, "train", data_dir, latents_dir)
    if len(train.tasks) > n_tasks:  # the dataset's own task columns (loader.tasks unset)
        raise ConfigError(f"loader.tasks gives {len(train.tasks)} task ids but the agent's task input knows "
                          f"{n_tasks} (heads.task_names for dynamics.action_space={cfg.dynamics.action_space})")
    enc = LatentBatches(train, tok, device)
    batches = enc
    if extra_dir is not None:
        extra_latents = None
        if latents_dir is not None:
            extra_latents = extra_latents_dir(cfg, latents_dir)
            if not extra_latents.is_dir():
                raise FileNotFoundError(f"no latent cache of the extra source at {str(extra_latents)!r}; run "
                                        f"`dreamer4 encode --data {extra_dir} --out {extra_latents}` first")
        extra = make_loader(cfg, extra_loader_config(cfg, lc), "train", extra_dir, extra_latents)
        batches = WithExtra(enc, LatentBatches(extra, tok, device))
    holdout = holdout_batch(cfg, lc, data_dir, latents_dir, enc.encode)
    record = fit_agent(cfg, run_dir, BatchStream(batches), holdout, dynamics_ckpt=dyn, device=device,
                       extra_record={"world_model": world_model_identity(dyn) if dyn is not None else None,
                                     "terminations": terminations,
                                     "extra_source": str(extra_dir) if extra_dir is not None else None})
    final = record["final"]
    if is_main():  # one summary line per run, not per rank
        print(f"agent: {record['steps']} steps in {record['train_time_s']:.0f}s; holdout BC nll "
              f"{final.get('holdout_bc', float('nan')):.3f} (acc {final.get('holdout_bc_acc', float('nan')):.3f}), "
              f"reward nll {final.get('holdout_reward', float('nan')):.4f} → {run_dir}/results.json")
    return record


# --------------------------------------------------------------------------- Phase 3


def check_imagine(cfg: Config) -> None:
    C = cfg.dynamics.transformer.context
    if cfg.imagine.context > C - 1:
        raise ConfigError(f"imagine.context={cfg.imagine.context} must be ≤ C − 1 = {C - 1} "
                          f"(dynamics.transformer.context={C}; the window includes the frame being generated)")
    if not cfg.agent.world_model:
        raise ConfigError("imagination training needs a world model (agent.world_model=true)")


def freeze_for_imagination(model: AgentModel) -> None:
    """Only the policy and value heads learn in Phase 3."""
    model.requires_grad_(False)
    model.heads.policy.requires_grad_(True)
    model.heads.value.requires_grad_(True)


@torch.no_grad()
def evaluate_imagine(model: AgentModel, prior, holdout: dict, cfg: Config, device: torch.device) -> dict:
    """Rollouts from fixed holdout contexts with a fixed generator: imagined return, reward, PMPO stats."""
    g = torch.Generator(device=device).manual_seed(cfg.seed + 2)
    Tc = cfg.imagine.context
    action = to_device(holdout["action"], device)
    action = {k: v[:, :Tc] for k, v in action.items()} if isinstance(action, dict) else action[:, :Tc]
    out = rollout(model, cfg.objective, cfg.sampling, holdout["z"][:, :Tc].to(device).float(),
                  holdout["task"].to(device), cfg.imagine.horizon, context_action=action,
                  context_mask=holdout["action_mask"][:, :Tc].to(device), generator=g)
    loss = imagination_loss(model, prior, out["features"], out["action"], cfg.agent)
    return {f"holdout_{k}": float(v) for k, v in {**loss.terms, **loss.metrics}.items()}


def imagine_batch(model: AgentModel, cfg: Config, batch: dict, device: torch.device) -> dict:
    """One rollout per context of `batch` with the current policy (`rollout`, `imagine.horizon` frames)."""
    model.dynamics.eval()
    return rollout(model, cfg.objective, cfg.sampling, batch["z"].to(device).float(), batch["task"].to(device),
                   cfg.imagine.horizon, context_action=to_device(batch["action"], device),
                   context_mask=batch["action_mask"].to(device))


def fit_imagine(cfg: Config, run_dir: str | Path, contexts, holdout: dict, agent_ckpt: str | Path,
                device: torch.device | None = None, extra_record: dict | None = None) -> dict:
    """Phase 3 on any resumable iterator of context batches (dicts with `z`, `action`,
    `action_mask`, `task`; `imagine.context` frames each)."""
    check_imagine(cfg)
    device = device or _setup(cfg)
    model = load_agent(cfg, agent_ckpt, device)
    freeze_for_imagination(model)
    prior = copy.deepcopy(model.heads.policy).requires_grad_(False).eval()
    scales = {"policy": 1.0, "value": 1.0}  # imagine.{policy,value}_scale are applied in the loss
    ic = cfg.imagine

    def step_fn(batch: dict) -> dict:
        out = imagine_batch(model, cfg, batch, device)
        loss = imagination_loss(model, prior, out["features"], out["action"], cfg.agent, ic.policy_scale,
                                ic.value_scale)
        B = batch["z"].shape[0]
        return {"loss": weighted_sum(loss.terms, scales), **{k: v.detach() for k, v in loss.terms.items()},
                **loss.metrics, "tokens": B * ic.horizon * model.dynamics.tokens_per_frame}

    run = RunDir(run_dir, agent=True)
    warmup = None
    if ic.value_warmup and not (Path(run_dir) / "checkpoints" / "last.pt").is_file():  # a resume has it
        warmup = warm_up_value(model, cfg, contexts, device)
    summary = train_loop(cfg, run, model, step_fn, contexts,
                         lambda: evaluate_imagine(model, prior, holdout, cfg, device),
                         extra_modules={"prior": prior}, device=device, desc="imagine")
    record = run_record(cfg, agent=True)
    record.update({"kind": "imagine", "init_from": str(agent_ckpt), "params": num_params(model),
                   "trained_params": sum(p.numel() for p in model.parameters() if p.requires_grad),
                   **(extra_record or {}), **_summary(run, summary)})
    if warmup is not None:
        record["value_warmup"] = warmup
    run.finish(record)
    return record


def warm_up_value(model: AgentModel, cfg: Config, contexts, device: torch.device) -> dict:
    """`imagine.value_warmup`: the first `value_warmup_rollouts` context batches, imagined with the BC
    policy (Phase 3 has not updated it yet), fit the value head alone (`fit_value`). Those batches are
    drawn from the stream ahead of the first update, so a run is the same sequence of batches every time."""
    ic = cfg.imagine
    features = [imagine_batch(model, cfg, next(contexts), device)["features"] for _ in range(ic.value_warmup_rollouts)]
    stats = fit_value(model, torch.cat(features), cfg.agent, ic.value_warmup, cfg.optim.lr)
    if is_main():
        print(f"imagine: value warm-up {ic.value_warmup} steps on {stats['rollouts']} rollouts: positive "
              f"advantages {stats['pos_frac_before']:.2f} → {stats['pos_frac_after']:.2f}, mean "
              f"{stats['adv_mean_before']:.4f} → {stats['adv_mean_after']:.4f}")
    return stats


def train_imagine(cfg: Config, run_dir: str | Path | None = None, agent_ckpt: str | Path | None = None,
                  data_dir: str | Path | None = None, tokenizer_dir: str | Path | None = None,
                  latents_dir: str | Path | None = None, world_model: dict | None = None) -> dict:
    """`dreamer4 train imagine`: Phase 3 from the Phase 2 checkpoint `agent_ckpt` (default
    `<runs_dir>/agent/checkpoints/last.pt`); inputs as `train_agent`'s. The world model imagination
    runs in is the one the Phase 2 run was finetuned from; `world_model` (an identity,
    `world_model_identity`; default: that of `<runs_dir>/dynamics` if it exists) must match the one the
    Phase 2 run recorded — an agent made on another world model is an error."""
    check_imagine(cfg)
    paths = default_paths(cfg)
    run_dir = Path(run_dir) if run_dir is not None else paths["imagine"]
    agent_ckpt = Path(agent_ckpt) if agent_ckpt is not None else paths["agent"] / "checkpoints" / "last.pt"
    if not agent_ckpt.is_file():
        raise FileNotFoundError(f"no agent checkpoint at {str(agent_ckpt)!r}; run `dreamer4 train agent` first")
    if world_model is None and paths["dynamics"].is_file():
        world_model = world_model_identity(paths["dynamics"])
    made_on = agent_record(agent_ckpt).get("world_model")
    check_world_model(made_on, world_model, f"agent checkpoint {str(agent_ckpt)!r}")
    data_dir = Path(data_dir) if data_dir is not None else cfg.path(cfg.data_dir)
    device = _setup(cfg)
    ic = cfg.imagine
    lc = dataclasses.replace(cfg.loader, batch_size=ic.batch_size, seq_len=ic.context, long_every=0,
                             length_schedule="alternating", single_image_frac=0.0, relevant_frac=ic.relevant_frac)
    tok, latents_dir = _inputs(cfg, tokenizer_dir, latents_dir, device)
    train = make_loader(cfg, lc, "train", data_dir, latents_dir)
    enc = LatentBatches(train, tok, device)
    holdout = holdout_batch(cfg, lc, data_dir, latents_dir, enc.encode)
    t0 = time.perf_counter()
    record = fit_imagine(cfg, run_dir, BatchStream(enc), holdout, agent_ckpt, device=device,
                         extra_record={"world_model": made_on})
    final = record["final"]
    if is_main():  # one summary line per run, not per rank
        print(f"imagine: {record['steps']} steps in {time.perf_counter() - t0:.0f}s; holdout imagined return "
              f"{final.get('holdout_return', float('nan')):.4f}, KL to prior {final.get('holdout_kl', float('nan')):.4f} "
              f"→ {run_dir}/results.json")
    return record
