"""The FPS regression gate's measurement as a pytest-benchmark: its `--benchmark-json` output is the
committed baseline `benchmarks/baselines/<profile>-fps.json` that `dreamer4 regress fps` reads
(`dreamer4.experiments.fps`, gated by `dreamer4.experiments.regress`; docs/cascade.md "Regression gates").

Refresh: `make regress-baseline PROFILE=small`, i.e.
`DREAMER4_BENCH_PROFILE=small .venv/bin/python -m pytest -q benchmarks/test_bench_regress.py --benchmark-only
--benchmark-json benchmarks/baselines/small-fps.json`. Threads: `DREAMER4_BENCH_THREADS` (default 1, as
`dreamer4 regress fps --threads`; a baseline is compared only at its own thread count).

The gated number is `extra_info["fps_normalized"]` (interactive FPS at K=4 with decode × the seconds of
a fixed reference workload timed interleaved with it: frames per reference unit); the benchmark's own
timing stats are of the whole measurement (one round) and are not gated.
"""

import os

from dreamer4.experiments.fps import measure_fps

PROFILE = os.environ.get("DREAMER4_BENCH_PROFILE", "small")
THREADS = int(os.environ.get("DREAMER4_BENCH_THREADS", "1"))


def test_fps_normalized(benchmark):
    out = {}
    benchmark.pedantic(lambda: out.update(measure_fps(PROFILE, threads=THREADS)), rounds=1, iterations=1)
    benchmark.extra_info.update(out)
    assert out["fps_normalized"] > 0 and out["fps"] > 0
