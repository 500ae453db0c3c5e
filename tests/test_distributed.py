"""Scaling out (`dreamer4.train.distributed`, docs/scaling.md) on CPU with gloo: 2 ranks × B/2 rows
train the same smoke tokenizer as 1 process × B rows; training through the bare module (the `.module`
bug) is caught; only rank 0 writes; a 1-process checkpoint resumes on 2 ranks; FSDP (fully_shard)
gives the same model and a checkpoint a single process can load; the dynamics and agent trainers run
on 2 ranks under DDP and FSDP.

One `torch.multiprocessing.spawn` of 2 ranks runs every multi-process job (module fixture), so the
file costs one interpreter start-up per rank. The tokenizer loss is made deterministic
(`mask_prob_max=0`: no MAE masking) so that equal gradients mean equal parameters; its terms are
plain means over the batch, so N ranks × B/N rows have exactly the global batch's gradient.
"""

from __future__ import annotations

import builtins
import json
import os
import socket
from datetime import timedelta
from pathlib import Path

import pytest
import torch

from dreamer4.config_load import load_config
from dreamer4.errors import ConfigError

WORLD = 2
B = 4  # global batch: 2 rows per rank
# fp32 whatever `auto` resolves to here: the equivalence is exact up to fp32 rounding only, while bf16
# autocast rounds each rank's half-batch activations differently from the full batch's (a 5e-2 parameter
# gap after 4 steps on an AVX-512 BF16 CPU). The bf16 path has its own forced smoke tests.
OVERRIDES = ["train.steps=4", "train.ckpt_every=2", "train.eval_every=2", "train.log_every=1",
             "train.threads=1", "train.precision=fp32", "optim.warmup_steps=1", "optim.lr=0.001", f"tokenizer.batch_size={B}",
             "tokenizer.mask_prob_max=0.0", "tokenizer.lpips_weight=0.2", "tokenizer.lpips_backbone=random"]


def _cfg(*extra: str):
    return load_config("smoke", overrides=[*OVERRIDES, *extra])


def _global_batch(i: int) -> dict:
    """Global batch i: a pure function of i (like `SequenceLoader.batch`)."""
    tc = _cfg().tokenizer
    g = torch.Generator().manual_seed(100 + i)
    return {"image": torch.randint(0, 256, (B, tc.seq_len, tc.image_size, tc.image_size, 3), generator=g,
                                   dtype=torch.uint8)}


def _holdout() -> torch.Tensor:
    return _global_batch(999)["image"][:2]


def _local_state(model) -> dict:
    """This rank's copy of the model's state (FSDP shards gathered: a collective)."""
    return {k: (v.full_tensor() if hasattr(v, "full_tensor") else v).detach().clone()
            for k, v in model.state_dict().items()}


def _fit(cfg, run_dir, spy: dict | None = None):
    """`fit_tokenizer` on the synthetic stream; `spy` receives the trained (local) model state."""
    import dreamer4.train.tokenizer as T

    if spy is not None:
        real = T.train_loop

        def train_loop(cfg, run, model, *a, **kw):
            spy["init"] = {k: v.detach().clone() for k, v in model.state_dict().items()}
            out = real(cfg, run, model, *a, **kw)
            spy["model"] = _local_state(model)
            return out

        T.train_loop = train_loop
    try:
        return T.fit_tokenizer(cfg, run_dir, T.BatchStream(_global_batch), _holdout(), device=torch.device("cpu"))
    finally:
        if spy is not None:
            T.train_loop = real


def _latent_batch(cfg, i: int, B: int | None = None) -> dict:
    """Global batch i of synthetic latents with everything the dynamics and agent trainers read."""
    from dreamer4.envs.tasks import AGENT_TASKS

    g = torch.Generator().manual_seed(1000 + i)
    lc = cfg.loader
    T = lc.long_seq_len if lc.long_every and (i + 1) % lc.long_every == 0 else lc.seq_len
    B = B or lc.batch_size
    z = torch.rand(B, T, cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim, generator=g) * 2 - 1
    return {"z": z, "action": torch.randint(0, 17, (B, T), generator=g),
            "action_mask": torch.rand(B, T, generator=g) > 0.2, "single_image": torch.arange(B) == B - 1,
            "task": torch.randint(0, len(AGENT_TASKS), (B,), generator=g), "relevant": torch.arange(B) < B // 2,
            "task_reward": (torch.rand(B, T, generator=g) > 0.7).float()}


def _frames(batch: dict, T: int) -> dict:
    return {k: v[:, :T] if v.ndim > 1 else v for k, v in batch.items()}


def _train_the_rest(mode: str, out: Path) -> dict:
    """Dynamics → agent (WM+BC) → agent (BC from scratch) → imagination, 2 steps each under
    `train.parallel=mode`; each phase's trained (local) model state."""
    import dreamer4.train.agent as A
    import dreamer4.train.dynamics as Dy
    from dreamer4.train.tokenizer import BatchStream

    states: dict = {}

    def spy(module, name):
        real = module.train_loop

        def train_loop(cfg, run, model, *a, **kw):
            result = real(cfg, run, model, *a, **kw)
            states[name] = _local_state(model)
            return result

        module.train_loop = train_loop
        return real

    real_dy, real_a = spy(Dy, "dynamics"), spy(A, "agent")
    cpu = torch.device("cpu")
    over = ["train.steps=2", "train.ckpt_every=2", "train.eval_every=2", "train.log_every=1", "train.threads=1",
            "optim.warmup_steps=1", f"train.parallel={mode}"]
    cfg = load_config("smoke", overrides=over)
    sc, ic = cfg.sampling, cfg.imagine
    try:
        Dy.fit_dynamics(cfg, out / "dynamics", BatchStream(lambda i: _latent_batch(cfg, i)),
                        _frames(_latent_batch(cfg, 3), sc.eval_context + sc.eval_frames), device=cpu)
        A.fit_agent(cfg, out / "agent", BatchStream(lambda i: _latent_batch(cfg, i)),
                    _frames(_latent_batch(cfg, 3), 4), dynamics_ckpt=out / "dynamics" / "checkpoints" / "last.pt",
                    device=cpu)
        states["agent_wm"] = states.pop("agent")
        bc = load_config("smoke", overrides=[*over, "agent.world_model=false"])
        A.fit_agent(bc, out / "bc", BatchStream(lambda i: _latent_batch(bc, i)), _frames(_latent_batch(bc, 3), 4),
                    device=cpu)
        states["agent_bc"] = states.pop("agent")
        contexts = BatchStream(lambda i: _frames(_latent_batch(cfg, i, ic.batch_size), ic.context))
        A.fit_imagine(cfg, out / "imagine", contexts, _frames(_latent_batch(cfg, 7, ic.batch_size), ic.context),
                      out / "agent" / "checkpoints" / "last.pt", device=cpu)
        states["imagine"] = states.pop("agent")
    finally:
        Dy.train_loop, A.train_loop = real_dy, real_a
    return states


# --------------------------------------------------------------------------- the 2-rank jobs


def _record_writes(log: list, root: Path):
    """Log every file this process opens for writing or renames into place under `root`."""
    real_open, real_replace = builtins.open, os.replace

    def under(p) -> bool:
        try:
            return Path(os.fspath(p)).resolve().is_relative_to(root)
        except TypeError:  # a file descriptor
            return False

    def spy_open(file, mode="r", *a, **kw):
        if any(c in mode for c in "wax+") and under(file):
            log.append(str(file))
        return real_open(file, mode, *a, **kw)

    def spy_replace(src, dst, *a, **kw):
        if under(dst):
            log.append(str(dst))
        return real_replace(src, dst, *a, **kw)

    builtins.open, os.replace = spy_open, spy_replace


def _worker(rank: int, port: int, out: str) -> None:
    import torch.distributed as dist

    import dreamer4.train.distributed as D

    torch.set_num_threads(1)
    out = Path(out)
    # A short timeout: a collective that one rank never joins fails the test instead of hanging it.
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=WORLD,
                            timeout=timedelta(seconds=60))
    result: dict = {}
    try:
        writes: list = []
        _record_writes(writes, out.resolve())
        shards: list = []
        real_shard = D.shard_batch
        D.shard_batch = lambda *a: shards.append(real_shard(*a)) or shards[-1]
        spy: dict = {}
        try:
            _fit(_cfg(), out / "ddp", spy)  # auto → ddp at the smoke profile
        finally:
            D.shard_batch = real_shard
        result["ddp"], result["writes"], result["shards"] = spy["model"], list(writes), shards

        # The `.module` bug: the step runs on the bare model, outside DDP's forward.
        real_call = D.Parallel.__call__
        D.Parallel.__call__ = lambda self, fn, *args: fn(*args)
        try:
            spy = {}
            _fit(_cfg(), out / "bypass", spy)
            result["bypass"] = spy["model"]
        finally:
            D.Parallel.__call__ = real_call

        _fit(_cfg(), out / "resumed")  # 1-process runs, crashed after their step-2 checkpoint …
        _fit(_cfg("train.parallel=fsdp"), out / "resumed-fsdp")  # … (another mode: not in the config hash)
        _fit(_cfg("train.parallel=fsdp"), out / "fsdp")
        for mode in ("ddp", "fsdp"):
            result[f"rest-{mode}"] = _train_the_rest(mode, out / f"rest-{mode}")
    finally:
        torch.save(result, out / f"rank{rank}.pt")
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    import torch.multiprocessing as mp

    import dreamer4.train.loop as loop

    root = tmp_path_factory.mktemp("dist")
    single: dict = {}
    _fit(_cfg(), root / "single", single)

    # A 1-process run killed after its step-2 checkpoint, to be resumed on 2 ranks.
    real_save = loop.save_checkpoint

    def save_then_die(path, *, step, **kw):
        if step == 4:
            raise KeyboardInterrupt
        return real_save(path, step=step, **kw)

    loop.save_checkpoint = save_then_die
    try:
        for name in ("resumed", "resumed-fsdp"):
            with pytest.raises(KeyboardInterrupt):
                _fit(_cfg(), root / name)
    finally:
        loop.save_checkpoint = real_save

    mp.spawn(_worker, args=(_free_port(), str(root)), nprocs=WORLD, join=True)
    ranks = [torch.load(root / f"rank{r}.pt", weights_only=False) for r in range(WORLD)]
    return {"root": root, "single": single, "ranks": ranks}


def _ckpt(path: Path) -> dict:
    return torch.load(path / "checkpoints" / "last.pt", weights_only=True)


def _distance(a: dict, single: dict) -> float:
    """‖a − single‖ / ‖single − init‖ over all parameters: how far `a` is from the 1-process model,
    relative to how far training moved it. (Elementwise tolerances do not work: AdamW's first
    steps are ≈ lr·sign(g), so a gradient that is ≈ 0 may flip sign under a different summation
    order and move one weight by ~lr.)"""
    init, end = single["init"], single["model"]
    assert a.keys() == end.keys()
    num = sum(float((a[k].double() - end[k].double()).square().sum()) for k in end)
    den = sum(float((end[k].double() - init[k].double()).square().sum()) for k in end)
    return (num / den) ** 0.5


SAME = 1e-3  # measured: 4e-5 for 2 ranks vs 1 process; 0.5 for the `.module` bug


# --------------------------------------------------------------------------- tests


def test_each_rank_trains_on_its_rows_of_the_global_batch(runs):
    s0, s1 = (r["shards"] for r in runs["ranks"])
    assert len(s0) == len(s1) == 4  # one batch per step
    for i, (a, b) in enumerate(zip(s0, s1)):
        assert a["image"].shape[0] == b["image"].shape[0] == B // WORLD
        assert torch.equal(torch.cat([a["image"], b["image"]]), _global_batch(i)["image"])


def test_two_ranks_train_the_one_process_model(runs):
    r0, r1 = (r["ddp"] for r in runs["ranks"])
    for k in r0:  # DDP keeps the replicas identical, bit for bit
        assert torch.equal(r0[k], r1[k]), k
    assert _distance(r0, runs["single"]) < SAME  # … and equal to 1 process × the global batch (fp32)
    for k, v in _ckpt(runs["root"] / "ddp")["model"].items():  # rank 0 saved the bare model's state
        assert torch.equal(v, r0[k]), k
    a, b = _ckpt(runs["root"] / "ddp"), _ckpt(runs["root"] / "single")
    torch.testing.assert_close(a["extra"]["loss_norm"]["mean_sq"], b["extra"]["loss_norm"]["mean_sq"],
                               rtol=1e-5, atol=0)  # RunningRMS saw the global batch's terms
    assert a["loader"] == b["loader"] == {"index": 4}  # data position: global batches, any world size
    assert len(a["rank_rng"]) == WORLD and "rank_rng" not in b


def test_training_outside_the_wrapper_is_caught(runs):
    """The bug this guards against: forward on the bare module trains one model per rank."""
    r0, r1 = (r["bypass"] for r in runs["ranks"])
    assert not all(torch.equal(r0[k], r1[k]) for k in r0)  # the replicas diverged …
    assert _distance(r0, runs["single"]) > 100 * SAME  # … far from the 1-process model


def test_only_rank_zero_writes(runs):
    w0, w1 = (r["writes"] for r in runs["ranks"])
    assert w1 == []
    names = {Path(p).name for p in w0}
    assert {"config.yaml", "metrics.jsonl", "last.pt", "results.json"} <= names
    train = [json.loads(line) for line in (runs["root"] / "ddp" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in train if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4]  # one line per step, not one per rank
    single = [json.loads(line) for line in (runs["root"] / "single" / "metrics.jsonl").read_text().splitlines()]
    for a, b in zip(train, single):  # logged metrics are the global batch's (rank means)
        if a["kind"] == "train":
            assert a["mse"] == pytest.approx(b["mse"], rel=1e-4)


@pytest.mark.parametrize("name", ["resumed", "resumed-fsdp"])
def test_one_process_checkpoint_resumes_on_two_ranks(runs, name):
    """Model, optimizer, schedule and data position carry over (DDP; FSDP shards them on load)."""
    ckpt = _ckpt(runs["root"] / name)
    assert ckpt["step"] == 4 and ckpt["loader"] == {"index": 4}
    assert _distance(ckpt["model"], runs["single"]) < SAME
    lines = (runs["root"] / name / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines if json.loads(x)["kind"] == "train"] == [1, 2, 3, 4]


def test_fsdp_trains_the_same_model_and_saves_it_unsharded(runs):
    from dreamer4.tokenizer import Tokenizer
    from dreamer4.train.loop import make_optimizer

    a, b = _ckpt(runs["root"] / "fsdp"), _ckpt(runs["root"] / "single")
    assert _distance(a["model"], runs["single"]) < SAME
    cfg = _cfg()
    tok = Tokenizer(cfg.tokenizer)
    tok.load_state_dict(a["model"])  # a single process loads it as is
    opt = make_optimizer(tok, cfg.optim)
    opt.load_state_dict(a["optimizer"])
    assert a["optimizer"]["param_groups"] == b["optimizer"]["param_groups"]
    for i, s in b["optimizer"]["state"].items():
        for k in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(a["optimizer"]["state"][i][k], s[k], atol=1e-7, rtol=1e-3)


@pytest.mark.parametrize("mode", ["ddp", "fsdp"])
def test_every_trainer_runs_on_two_ranks(runs, mode):
    """Dynamics, agent (WM+BC and BC from scratch) and imagination training: the ranks end with one
    model (under FSDP this also checks that data-dependent extra forward passes — shortcut
    forcing's bootstrap — do not desynchronise the collectives), and rank 0 saved it."""
    a, b = (r[f"rest-{mode}"] for r in runs["ranks"])
    assert set(a) == {"dynamics", "agent_wm", "agent_bc", "imagine"}
    for phase in a:
        for k in a[phase]:
            assert torch.equal(a[phase][k], b[phase][k]), (phase, k)
    for phase, folder in (("dynamics", "dynamics"), ("agent_wm", "agent"), ("agent_bc", "bc"), ("imagine", "imagine")):
        saved = _ckpt(runs["root"] / f"rest-{mode}" / folder)
        assert saved["step"] == 2
        for k, v in saved["model"].items():
            assert torch.equal(v, a[phase][k]), (phase, k)


def test_resolve_mode_and_shard_batch():
    from dreamer4.train.distributed import resolve_mode, shard_batch

    assert resolve_mode("auto", "gpu", 1) == "none" and resolve_mode("fsdp", "paper", 1) == "none"
    assert resolve_mode("auto", "smoke", 2) == "ddp" and resolve_mode("auto", "small", 8) == "ddp"
    assert resolve_mode("auto", "gpu", 2) == "fsdp" and resolve_mode("auto", "paper", 8) == "fsdp"
    assert resolve_mode("ddp", "paper", 4) == "ddp"
    with pytest.raises(ConfigError, match="independent"):
        resolve_mode("none", "smoke", 2)
    batch = {"z": torch.arange(12).reshape(6, 2), "action": {"keys": torch.arange(6)}, "T": torch.tensor(2)}
    parts = [shard_batch(batch, r, 3) for r in range(3)]
    assert torch.equal(torch.cat([p["z"] for p in parts]), batch["z"])
    assert parts[1]["action"]["keys"].tolist() == [2, 3] and parts[2]["T"] == 2
    with pytest.raises(ValueError, match="not divisible"):
        shard_batch(batch, 0, 4)
    with pytest.raises(ValueError, match="disagree"):
        shard_batch({"a": torch.zeros(4), "b": torch.zeros(3)}, 0, 2)
