"""Command line: `dreamer4 <command>` / `python -m dreamer4 <command>`.

Every command takes `--profile P`, optional `--config FILE` (repeatable; a path relative to the
repository also works from elsewhere, e.g. `dreamer4/profiles/vpt_gpu.yaml`) and `key.sub=value`
overrides, resolved by `dreamer4.config_load.load_config`. Overrides may come anywhere after the command
(also after its options: `import-vpt SRC --out DIR vpt.height=144`). Commands import their
implementation lazily so `dreamer4 --help` stays fast.

Errors: a project error — bad input, not a bug (`PROJECT_ERRORS`: a config key or value, a dataset
folder, manifest or episode file, a checkpoint, the I3D weights, a missing input file) — is printed
as one line on stderr naming the file, key or value and what was expected, exit status 2, no
traceback. `--debug` (anywhere on the line) re-raises it with the full traceback. Anything else is a
bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys

from dreamer4.config import PROFILES
from dreamer4.config_load import dump_yaml, load_config
from dreamer4.errors import ConfigError, one_line


# (module, class, label) of the project errors, most specific first. Looked up in `sys.modules` rather
# than imported: an exception of a class exists only once its module was imported, and importing
# `train.checkpoint` / `metrics.i3d` (torch) just to print a config error would cost seconds.
PROJECT_ERRORS = (
    ("dreamer4.errors", "ConfigError", "config error"),  # SpecError subclasses it
    ("dreamer4.data.episodes", "DatasetError", "dataset error"),  # EpisodeError: one episode file
    ("dreamer4.train.checkpoint", "CheckpointError", "checkpoint error"),
    ("dreamer4.metrics.i3d", "I3DWeightsError", "I3D weights"),
    ("builtins", "FileNotFoundError", "file not found"),  # a missing input named by the command line
)


def project_error(e: BaseException) -> str | None:
    """The label of `e` if it is a project error (`PROJECT_ERRORS`), else None (a bug)."""
    for module, name, label in PROJECT_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None and isinstance(e, cls):
            return label
    return None


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="small", choices=PROFILES)
    p.add_argument("--config", action="append", default=[], metavar="FILE", help="YAML overlay")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted config overrides")


def _config_file(path: str) -> str:
    """A `--config` path as given, else relative to the repository (like `_spec_file`)."""
    from pathlib import Path

    from dreamer4.config import REPO_ROOT

    return path if Path(path).exists() or Path(path).is_absolute() else str(REPO_ROOT / path)


def _config(args: argparse.Namespace):
    return load_config(args.profile, [_config_file(f) for f in args.config], args.overrides)


def _cmd_config_show(args):
    print(dump_yaml(_config(args)), end="")


def _cmd_eval_dynamics(args):
    from dreamer4.experiments.rollouts import evaluate_dynamics

    r = evaluate_dynamics(_config(args), args.tokenizer, args.dynamics, args.latents, args.data, args.out,
                          windows=args.windows, context=args.context, horizon=args.horizon,
                          long_windows=args.long_windows, long_frames=args.long_frames)
    c, lr = r["continuation"], r["long_rollout"]
    print(f"eval dynamics: model {c['model']['psnr']:.2f} dB vs copy-last-frame {c['copy_last_frame']['psnr']:.2f} dB "
          f"(ceiling {c['tokenizer_ceiling']['psnr']:.2f}); {lr['frames']}-frame rollouts "
          f"{'bounded' if lr['bounded'] else 'NOT bounded'}")


def _cmd_data_collect(args):
    from dreamer4.data.collect import collect

    collect(_config(args), out=args.out, domain=args.domain)


def _cmd_data_import_vpt(args):
    from pathlib import Path

    from dreamer4.data.vpt_import import import_vpt

    from dreamer4.data.episodes import DatasetError
    from dreamer4.data.vpt import RecordingError

    out = args.out if args.out is not None else Path("data/vpt") / args.profile
    try:
        import_vpt(args.src, out, _config(args))
    except (RecordingError, DatasetError) as e:  # they name the file and what is wrong
        print(f"dreamer4: import-vpt: {e}", file=sys.stderr)
        raise SystemExit(1) from None


def _cmd_data_contractor_eval(args):
    from dreamer4.data.contractor_eval import evaluate

    evaluate(_config(args), episodes=args.episodes, steps=args.steps, out=args.out)


def _cmd_train_tokenizer(args):
    from dreamer4.train.tokenizer import train_tokenizer

    train_tokenizer(_config(args), run_dir=args.run_dir, data_dir=args.data)


def _cmd_train_dynamics(args):
    from dreamer4.train.dynamics import train_dynamics

    train_dynamics(_config(args), run_dir=args.run_dir, latents_dir=args.latents,
                   data_dir=args.data, init_from=args.init_from)


def _cmd_train_agent(args):
    from dreamer4.train.agent import train_agent

    train_agent(_config(args), run_dir=args.run_dir, data_dir=args.data, tokenizer_dir=args.tokenizer,
                dynamics_ckpt=args.dynamics, latents_dir=args.latents)


def _cmd_train_imagine(args):
    from dreamer4.train.agent import train_imagine

    train_imagine(_config(args), run_dir=args.run_dir, agent_ckpt=args.agent, data_dir=args.data,
                  tokenizer_dir=args.tokenizer, latents_dir=args.latents)


def _cmd_diamond_eval(args):
    from dreamer4.experiments.diamond import run

    report = run(args.profile, args.spec, args.overrides, args.rows, args.out, files=args.config, seeds=args.seeds)
    for claim in report["claims"]:
        print(f"{claim['verdict']:>14}: {claim['name']} ({claim['detail']})")
    print(f"→ {report['out']}")


def _cmd_encode(args):
    from dreamer4.train.encode import encode_dataset

    encode_dataset(_config(args), run_dir=args.run_dir, data_dir=args.data, out=args.out)


def _spec_file(path: str) -> str:
    """A spec path as given, else relative to the repository (so `ablations/...` works anywhere)."""
    from pathlib import Path

    from dreamer4.config import REPO_ROOT

    return path if Path(path).exists() or Path(path).is_absolute() else str(REPO_ROOT / path)


def _add_spec_common(p: argparse.ArgumentParser, positional_spec: bool = False) -> None:
    if positional_spec:
        p.add_argument("spec", help="spec file, e.g. ablations/cascade.yaml")
    else:
        p.add_argument("--spec", default="ablations/cascade.yaml", help="spec file (default: %(default)s)")
    p.add_argument("--profile", default="small", choices=PROFILES)
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted overrides of the profile config, applied before the spec")


def _cmd_spec_show(args):
    from dreamer4.experiments.resolve import format_rows, resolve
    from dreamer4.experiments.spec import load_spec

    spec = load_spec(_spec_file(args.spec))
    print(format_rows(spec, resolve(spec, args.profile, args.overrides), args.profile), end="")


def _load_measure(ref: str | None, flag: str = "--measure"):
    if ref is None:
        return None  # run_cascade's DEFAULT_MEASURE / DEFAULT_STAGES
    import importlib

    module, _, name = ref.partition(":")
    if not name:
        raise ConfigError(f"{flag} {ref!r} must look like package.module:name")
    return getattr(importlib.import_module(module), name)


def _cmd_cascade_run(args):
    from dreamer4.experiments.cascade import run_cascade

    rows = [r for item in args.rows for r in item.split(",") if r] if args.rows else None
    try:
        measure, spec = _load_measure(args.measure), _spec_file(args.spec)
        stages = _load_measure(args.stages, "--stages")
        if args.jobs > 1:
            from dreamer4.experiments.cascade import run_parallel
            from dreamer4.experiments.spec import load_spec

            seeds = tuple(args.seeds) if args.seeds else load_spec(spec).seeds_at(args.profile)
            run_cascade(args.profile, spec, rows, measure, stages=stages, overrides=args.overrides,
                        results_root=args.results, seeds=seeds, prepare_only=True)
            argv = ["cascade", "run", "--spec", spec, "--profile", args.profile, "--results", args.results,
                    *([f"--rows={','.join(rows)}"] if rows else []),
                    *([f"--measure={args.measure}"] if args.measure else []),
                    *([f"--stages={args.stages}"] if args.stages else []), *args.overrides]
            run_parallel([*argv, "--seeds", *map(str, seeds)], args.jobs)
            return
        run_cascade(args.profile, spec, rows, measure, stages=stages, overrides=args.overrides,
                    results_root=args.results, seeds=args.seeds or None, claims=args.claims)
    except NotImplementedError as e:
        print(f"dreamer4: {e}", file=sys.stderr)
        raise SystemExit(3) from None


def _cmd_cascade_table(args):
    from dreamer4.report.tables import write_tables

    paths = write_tables(_spec_file(args.spec), args.profile, args.results, args.overrides)
    print(paths["md"].read_text(), end="")
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)


def _cmd_cascade_retime(args):
    from dreamer4.experiments.retime import retime

    rows = [r for item in args.rows for r in item.split(",") if r] if args.rows else None
    paths = retime(args.profile, _spec_file(args.spec), rows, results_root=args.results, seeds=args.seeds,
                   overrides=args.overrides, rounds=args.rounds)
    print(f"re-timed {len(paths)} (row, seed) pairs; `dreamer4 cascade table` reads them", file=sys.stderr)


def _cmd_cascade_compare(args):
    from dreamer4.report.reproduce import write_comparison

    path = write_comparison(_spec_file(args.spec), args.profile, args.results, args.against, args.overrides)
    print(path.read_text(), end="")
    print(f"wrote {path}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dreamer4", description=__doc__.splitlines()[0],
                                     epilog="Errors in a config, dataset, checkpoint or input file are one line on "
                                            "stderr with exit status 2; --debug shows their traceback.")
    parser.add_argument("--debug", action="store_true",
                        help="on an error, show the full traceback instead of one line (accepted anywhere on the line)")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("config", help="configuration tools").add_subparsers(dest="sub", required=True)
    show = p.add_parser("show", help="print the resolved config")
    _add_common(show)
    show.set_defaults(func=_cmd_config_show)

    data = sub.add_parser("data", help="datasets").add_subparsers(dest="sub", required=True)
    c = data.add_parser("collect", help="record contractor episodes into a dataset folder")
    _add_common(c)
    c.add_argument("--domain", default=None, choices=("overworld", "nether"))
    c.add_argument("--out", default=None, help="dataset folder (default: the profile's data_dir)")
    c.set_defaults(func=_cmd_data_collect)
    v = data.add_parser("import-vpt", help="import OpenAI VPT contractor recordings (mp4 + jsonl) "
                                           "into a dataset folder (resumable; docs/vpt.md)")
    v.add_argument("src", metavar="SRC", help="folder holding the recordings (any depth)")
    _add_common(v)
    v.add_argument("--out", default=None, help="dataset folder (default: data/vpt/<profile>)")
    v.set_defaults(func=_cmd_data_import_vpt)
    e = data.add_parser("contractor-eval", help="measure the contractor's milestone success rates")
    _add_common(e)
    e.add_argument("--episodes", type=int, default=64)
    e.add_argument("--steps", type=int, default=10000)
    e.add_argument("--out", default="results/data")
    e.set_defaults(func=_cmd_data_contractor_eval)

    train = sub.add_parser("train", help="training").add_subparsers(dest="sub", required=True)
    t = train.add_parser("tokenizer", help="train the causal tokenizer (resumable)")
    _add_common(t)
    t.add_argument("--run-dir", default=None)
    t.add_argument("--data", default=None)
    t.set_defaults(func=_cmd_train_tokenizer)

    t = train.add_parser("dynamics", help="train the interactive dynamics model (resumable)")
    _add_common(t)
    t.add_argument("--run-dir", default=None, help="default: runs/<profile>/dynamics")
    t.add_argument("--latents", default=None, help="latent cache from `dreamer4 encode`")
    t.add_argument("--data", default=None, help="dataset folder (actions, splits)")
    t.add_argument("--init-from", default=None, help="checkpoint to start from (long-only finetuning)")
    t.set_defaults(func=_cmd_train_dynamics)

    t = train.add_parser("agent", help="phase 2: finetune the world model with BC + reward heads")
    _add_common(t)
    for flag in ("--run-dir", "--data", "--tokenizer", "--dynamics", "--latents"):
        t.add_argument(flag, default=None)
    t.set_defaults(func=_cmd_train_agent)
    t = train.add_parser("imagine", help="phase 3: imagination training with PMPO")
    _add_common(t)
    for flag in ("--run-dir", "--agent", "--data", "--tokenizer", "--latents"):
        t.add_argument(flag, default=None)
    t.set_defaults(func=_cmd_train_imagine)

    dia = sub.add_parser("diamond", help="offline diamond challenge").add_subparsers(dest="sub", required=True)
    d = dia.add_parser("eval", help="train what is missing, evaluate every agent row, write the tables")
    _add_common(d)
    d.add_argument("--spec", default="ablations/diamond.yaml")
    d.add_argument("--rows", nargs="*", default=None, metavar="ID")
    d.add_argument("--seeds", nargs="*", type=int, default=None, metavar="S",
                   help="only these of the spec's training seeds (default: all; seeds may span sittings)")
    d.add_argument("--out", default=None)
    d.set_defaults(func=_cmd_diamond_eval)

    from dreamer4.experiments.actgen import add_parser as add_actgen_parser

    add_actgen_parser(sub)  # `dreamer4 actgen run|table|show`

    from dreamer4.experiments.regress import add_parser as add_regress_parser

    add_regress_parser(sub)  # `dreamer4 regress check|quality|fps|baseline|make-smoke-model|make-frames`

    from dreamer4.experiments.compare import add_parser as add_compare_parser

    add_compare_parser(sub)  # `dreamer4 compare A B`

    from dreamer4.play.cli import add_parser as add_play_parser

    add_play_parser(sub)  # `dreamer4 play` (docs/play.md)

    from dreamer4.experiments.golden import add_parser as add_golden_parser

    add_golden_parser(sub)  # `dreamer4 golden train`

    from dreamer4.experiments.gpu_check import add_parser as add_gpu_check_parser

    add_gpu_check_parser(sub)  # `dreamer4 gpu-check` (make gpu-check)

    enc = sub.add_parser("encode", help="cache a dataset's tokenizer latents")
    _add_common(enc)
    enc.add_argument("--run-dir", default=None, help="tokenizer run folder")
    enc.add_argument("--data", default=None)
    enc.add_argument("--out", default=None)
    enc.set_defaults(func=_cmd_encode)

    ev = sub.add_parser("eval", help="evaluate trained models").add_subparsers(dest="sub", required=True)
    e = ev.add_parser("dynamics", help="holdout continuations vs copy-last-frame, and long rollouts")
    _add_common(e)
    for flag in ("--tokenizer", "--dynamics", "--latents", "--data", "--out"):
        e.add_argument(flag, default=None)
    e.add_argument("--windows", type=int, default=128, help="continuation windows (default: %(default)s)")
    e.add_argument("--context", type=int, default=8, help="context frames (default: %(default)s)")
    e.add_argument("--horizon", type=int, default=16, help="continuation frames (default: %(default)s)")
    e.add_argument("--long-windows", type=int, default=8, help="long-rollout windows (default: %(default)s)")
    e.add_argument("--long-frames", type=int, default=128, help="long-rollout frames (default: %(default)s)")
    e.set_defaults(func=_cmd_eval_dynamics)

    spec = sub.add_parser("spec", help="declarative experiment specs").add_subparsers(dest="sub", required=True)
    s = spec.add_parser("show", help="resolve a spec at a profile and print each row's diff to its parent")
    _add_spec_common(s, positional_spec=True)
    s.set_defaults(func=_cmd_spec_show)

    cas = sub.add_parser("cascade", help="run a spec row by row; tables").add_subparsers(dest="sub", required=True)
    r = cas.add_parser("run", help="measure every row without a current result (resumable)")
    _add_spec_common(r)
    r.add_argument("--rows", action="append", metavar="ID[,ID...]", help="only these rows (repeatable)")
    r.add_argument("--results", default="results",
                   help="results root (default: %(default)s; a fresh folder reproduces beside the committed one)")
    r.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                   help="only these of the spec's seeds (default: all of them)")
    r.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="measure the pairs in N processes at once, after the shared stages (default: 1)")
    r.add_argument("--claims", default=None, help=argparse.SUPPRESS)  # --jobs's work queue (cascade.run_parallel)
    r.add_argument("--measure", default=None, metavar="MODULE:FUNC",
                   help="measure implementation (default: dreamer4.experiments.cascade.DEFAULT_MEASURE)")
    r.add_argument("--stages", default=None, metavar="MODULE:NAME",
                   help="shared stages, a tuple of cascade.Stage (default: dreamer4.experiments.cascade.DEFAULT_STAGES)")
    r.set_defaults(func=_cmd_cascade_run)
    tb = cas.add_parser("table", help="write table.{md,csv,tex} and claims.md from the result files")
    _add_spec_common(tb)
    tb.add_argument("--results", default="results", help="results root (default: %(default)s)")
    tb.set_defaults(func=_cmd_cascade_table)
    rt = cas.add_parser("retime", help="time every current row's FPS again from its kept checkpoint, all in one "
                                       "process (run it on an idle machine) → <row>/seed<S>.fps.json")
    _add_spec_common(rt)
    rt.add_argument("--rows", action="append", metavar="ID[,ID...]", help="only these rows (repeatable)")
    rt.add_argument("--results", default="results", help="results root (default: %(default)s)")
    rt.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S", help="only these seeds")
    rt.add_argument("--rounds", type=int, default=3, help="rounds over all pairs; FPS = the median (default: %(default)s)")
    rt.set_defaults(func=_cmd_cascade_retime)
    cp = cas.add_parser("compare", help="a reproduction (--results DIR) beside the committed results, row by row "
                                        "and claim by claim, with intervals → DIR/.../reproduction.md")
    _add_spec_common(cp)
    cp.add_argument("--results", required=True, help="the fresh reproduction's results root")
    cp.add_argument("--against", default="results", help="the committed results root (default: %(default)s)")
    cp.set_defaults(func=_cmd_cascade_compare)
    return parser


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse, letting `key=value` overrides follow options too: argparse stops filling a trailing
    `nargs="*"` positional at the first option, so `SRC --out DIR a.b=1` would leave `a.b=1` over."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv  # global, but accepted after the command too (where one adds it on a rerun)
    args, extra = parser.parse_known_args([a for a in argv if a != "--debug"])
    args.debug = debug
    stray = [x for x in extra if x.startswith("-") or "=" not in x]
    if stray or (extra and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(stray or extra)}")
    if extra:
        args.overrides = [*args.overrides, *extra]
    return args


def main(argv: list[str] | None = None) -> int:
    """Run one command; 0 on success, 2 on a project error (one line on stderr, module docstring)."""
    args = parse_args(argv)
    from dreamer4.records import code_version

    try:
        code_version()  # the code this run starts from (results written hours later still name it)
        args.func(args)
    except Exception as e:
        label = project_error(e)
        if label is None or args.debug:
            raise
        print(f"dreamer4: {label}: {one_line(e)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
