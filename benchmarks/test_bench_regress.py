"""The FPS regression gate as a benchmark: normalized interactive FPS of the profile's model (batch 1,
K = 4, KV cache, decode; `dreamer4.experiments.fps`) must stay within the gate's tolerance of the stored
baseline of this machine class, `benchmarks/baselines/<profile>-fps-<machine class>.json`
(`dreamer4.experiments.regress`; docs/cascade.md "Regression gates"). Skipped on a machine class without
a baseline (normalized FPS is not comparable across CPU kinds).

Refresh the baseline (and the quality gate's stored values): `make regress-baseline PROFILE=small`.
Profile: `DREAMER4_BENCH_PROFILE` (default small); threads: `DREAMER4_BENCH_THREADS` (default 1).
"""

import os

import pytest

from dreamer4.experiments import regress as R
from dreamer4.experiments.fps import machine_class, measure_fps

PROFILE = os.environ.get("DREAMER4_BENCH_PROFILE", "small")
THREADS = int(os.environ.get("DREAMER4_BENCH_THREADS", "1"))


def test_fps_within_the_gate_of_its_baseline(benchmark):
    path = R.fps_baseline_path(PROFILE)
    if not path.is_file():
        pytest.skip(f"no FPS baseline for machine class {machine_class()} ({path.name}): "
                    f"{R.fps_baseline_command(PROFILE)}")
    baseline = R.read_fps_baseline(path)
    out = {}
    benchmark.pedantic(lambda: out.update(measure_fps(PROFILE, threads=THREADS)), rounds=1, iterations=1)
    benchmark.extra_info.update(out)
    gate = R.judge_fps(out, baseline)
    assert gate.status == "pass", gate.message
