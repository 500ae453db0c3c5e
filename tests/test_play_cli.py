"""`dreamer4 play` on the command line: one-line errors with how to get a model, and `--replay LOG`
printing the recorded frames' hashes (a tiny random model stands in for the golden one)."""

import pytest

import dreamer4.play.cli as play_cli
import dreamer4.world_model as world_model
from dreamer4.cli import main
from dreamer4.envs.crafter import ACTION_NAMES
from dreamer4.play.record import Recorder, log_header
from dreamer4.play.session import PlaySession
from dreamer4.play.testing import tiny_starts, tiny_world_model


def test_no_model_says_how_to_get_one(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(world_model, "CHECKPOINTS", tmp_path / "checkpoints")  # as on a fresh clone
    with pytest.raises(SystemExit) as e:
        main(["play"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1
    assert "make golden-model" in err and "--model BUNDLE" in err and "--tokenizer RUN --dynamics RUN" in err


@pytest.mark.parametrize("argv, says", [
    (["play", "--tokenizer", "runs/x"], "--tokenizer RUN and --dynamics RUN go together"),
    (["play", "--model", "/nonexistent/bundle"], "no world-model bundle at '/nonexistent/bundle'"),
    (["play", "--replay", "/nonexistent/log.jsonl"], "cannot read play log"),
])
def test_bad_flags_are_one_line(argv, says, capsys):
    code = None
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code == 2 and says in err and len(err.splitlines()) == 1


def test_replay_prints_the_recorded_hashes(tmp_path, monkeypatch, capsys):
    model, starts = tiny_world_model(), tiny_starts()
    s = PlaySession(model, k=2, prefix=starts.prefix, starts=starts, compile=False, noise_seed=3)
    s.reset()
    rec = Recorder(tmp_path, log_header(s, threads=1), s.events, fps=10, seed=0)
    s.listeners.append(rec.event)
    frames = [s.step(ACTION_NAMES.index(a)) for a in ("move_left", "do", "noop")]
    for f in frames:
        rec.frame(f)
    log = tmp_path / rec.close()["log"]
    monkeypatch.setattr(play_cli, "load_model", lambda args: model)
    assert main(["play", "--replay", str(log)]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0] == "reset seed 0 overworld k 2"
    assert [line.split()[-1] for line in lines[1:]] == [f.hash for f in frames]
    assert "every hash equals the log's" in err

    other = tiny_world_model(seed=1)  # another model: refused, naming both
    monkeypatch.setattr(play_cli, "load_model", lambda args: other)
    with pytest.raises(SystemExit) as e:
        main(["play", "--replay", str(log)])
    assert e.value.code == 2 and "was recorded with 'tiny-random:0" in capsys.readouterr().err
