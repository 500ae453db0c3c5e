"""Bad input to the agent commands gets one line on stderr and exit status 2 (dreamer4.cli's mechanism):
an episode set without any death when the continuation head is on, a task id out of range, and an agent
checkpoint made on another world model."""

import json

import numpy as np
import pytest

from dreamer4 import cli
from dreamer4.agent.heads import TaskEmbedding, TaskError


def _dataset(root, n=3, T=12, died=False):
    from dreamer4.data.episodes import Episode, write_dataset

    def episode(seed):
        done = np.arange(T) == T - 1 if died else np.zeros(T, bool)
        return Episode(image=np.zeros((T, 64, 64, 3), np.uint8), action=np.zeros(T, np.int64),
                       reward=np.zeros(T, np.float32), done=done,
                       discount=np.where(done, 0.0, 1.0).astype(np.float32), events=np.zeros((T, 1), bool),
                       achievements=np.zeros((T, 1), np.int32), inventory=np.zeros((T, 0), np.int32),
                       event_names=("collect_wood",), inventory_names=(), domain="overworld", seed=seed)

    return write_dataset(root, [episode(i) for i in range(n)], ["train"] * (n - 1) + ["holdout"],
                         identity={"synthetic": True}).root


def _one_line_error(capsys, argv, *needles):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("dreamer4: "), err
    for n in needles:
        assert n in err, err
    return err


def test_no_termination_with_the_continuation_head_is_one_line(tmp_path, capsys):
    root = _dataset(tmp_path / "data")
    _one_line_error(capsys, ["train", "agent", "--profile", "smoke", f"data_dir={root}", f"runs_dir={tmp_path}/runs",
                             "agent.world_model=false", "agent.continuation=true"],
                    "dataset error", "no train episode", "ends in death", "agent.continuation=false")


def test_task_id_out_of_range_is_one_line(tmp_path, capsys):
    root = _dataset(tmp_path / "data", died=True)
    tasks = "[" + ",".join(["collect_wood"] * 23) + "]"  # 23 ids for a task input of 22
    _one_line_error(capsys, ["train", "agent", "--profile", "smoke", f"data_dir={root}", f"runs_dir={tmp_path}/runs",
                             "agent.world_model=false", f"loader.tasks={tasks}"],
                    "config error", "23 task ids", "knows 22")
    # the model's own check is a project error too (exit 2 with one line wherever an id comes from)
    with pytest.raises(TaskError, match="task id 22 outside"):
        import torch

        TaskEmbedding(22, 1, 8)(torch.tensor([3, 22]))
    assert cli.project_error(TaskError("x")) == "config error"


def test_agent_made_on_another_world_model_is_one_line(tmp_path, capsys):
    runs = tmp_path / "runs"
    dyn = runs / "dynamics"
    (dyn / "checkpoints").mkdir(parents=True)
    (dyn / "checkpoints" / "last.pt").write_bytes(b"this run's world model")
    (dyn / "results.json").write_text(json.dumps({"config_hash": "aaaaaaaaaaaa"}))
    agent = runs / "agent"
    (agent / "checkpoints").mkdir(parents=True)
    (agent / "checkpoints" / "last.pt").write_bytes(b"an agent")
    (agent / "results.json").write_text(json.dumps({"world_model": {
        "source": "golden:small", "dynamics_config_hash": "bbbbbbbbbbbb", "dynamics_sha256": "c" * 64}}))
    _one_line_error(capsys, ["train", "imagine", "--profile", "smoke", f"runs_dir={runs}"],
                    "checkpoint error", "golden:small", "bbbbbbbbbbbb", "retrain it on this world model")
