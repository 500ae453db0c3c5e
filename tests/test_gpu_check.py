"""The GPU check (`dreamer4.experiments.gpu_check`) tested without a GPU: `--device cpu` runs every stage
end to end (the fsdp stage really wraps the model in FSDP), the reduced gpu-profile config is valid and
builds, a missing GPU exits 2 with one line, and a failing stage exits 1 naming it."""

from __future__ import annotations

import pytest
import torch

import dreamer4.train.distributed as distributed
from dreamer4 import cli
from dreamer4.experiments import gpu_check

STAGE_NAMES = [name for name, _, _ in gpu_check.STAGES]


def _lines(out: str) -> dict[str, str]:
    """The check's stage lines by stage name."""
    rows = [line.split(None, 2) for line in out.splitlines() if line.startswith("gpu-check: ")]
    return {r[1]: r[2] for r in rows if len(r) == 3 and r[1] in STAGE_NAMES}


def test_cpu_check_runs_every_stage(monkeypatch, capsys):
    modes = []
    real_wrap = distributed.wrap

    def wrap(*args, **kwargs):
        par = real_wrap(*args, **kwargs)
        modes.append(par.mode)
        return par

    monkeypatch.setattr(distributed, "wrap", wrap)
    assert gpu_check.main("cpu") == 0
    out = capsys.readouterr().out
    lines = _lines(out)
    assert list(lines) == STAGE_NAMES and all(v.startswith("ok") for v in lines.values()), out
    assert "FPS (batch 1" in lines["streaming"] and "passed, 6 stages" in out
    assert modes == ["none", "none", "none", "none", "fsdp"]  # tokenizer, dynamics, agent, imagine, fsdp
    assert not torch.distributed.is_initialized()  # the one-rank group is gone again


def test_gpu_config_keeps_the_profile_structure_and_builds():
    from dreamer4.agent.heads import AgentModel
    from dreamer4.config_load import load_config
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.tokenizer import Tokenizer

    cfg, full = gpu_check.check_config("cuda"), load_config("gpu")
    assert (cfg.train.device, cfg.train.precision, cfg.train.compile, cfg.sampling.compile) == ("cuda", "bf16", True, True)
    for key in ("patch", "num_latents", "bottleneck_dim"):
        assert getattr(cfg.tokenizer, key) == getattr(full.tokenizer, key)
    t, ft = cfg.dynamics.transformer, full.dynamics.transformer
    assert (t.heads, t.kv_heads, t.temporal_every, t.temporal_mode) == (ft.heads, ft.kv_heads, ft.temporal_every,
                                                                        ft.temporal_mode)
    assert cfg.dynamics.spatial_tokens == full.dynamics.spatial_tokens and t.depth < ft.depth
    assert cfg.loader.long_seq_len > t.context  # long batches reach the sliding window
    with torch.device("meta"):  # shapes only: no memory, no GPU
        DynamicsModel.from_config(cfg), AgentModel.from_config(cfg), Tokenizer(cfg.tokenizer)


def test_no_gpu_exits_2_with_one_line(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as e:
        cli.main(["gpu-check"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("gpu-check: no CUDA device found (torch ") and "\n" not in err
    assert "run it on a machine with a GPU" in err


@pytest.mark.parametrize("verbose", [False, True])
def test_a_failing_stage_exits_1_and_names_it(monkeypatch, capsys, verbose):
    import dreamer4.train.dynamics as dynamics

    def broken(*args, **kwargs):
        raise ValueError("injected\nfailure")

    monkeypatch.setattr(dynamics, "dynamics_loss", broken)  # the dynamics and fsdp stages train with it
    assert gpu_check.main("cpu", verbose=verbose) == 1
    captured = capsys.readouterr()
    lines = _lines(captured.out)
    assert lines["tokenizer"].startswith("ok") and lines["streaming"].startswith("ok")
    assert lines["dynamics"].startswith("FAIL") and lines["dynamics"].endswith("ValueError: injected failure")
    assert lines["agent"].startswith("SKIP  (needs dynamics)") and lines["imagine"].startswith("SKIP  (needs agent)")
    assert "gpu-check: FAILED (dynamics, agent, imagine, fsdp)" in captured.out
    assert ("Traceback" in captured.err) == verbose
    assert not torch.distributed.is_initialized()
