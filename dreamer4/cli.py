"""Command line: `dreamer4 <command>` / `python -m dreamer4 <command>`.

Every command takes `--profile P`, optional `--config FILE` (repeatable) and trailing
`key.sub=value` overrides, resolved by `dreamer4.config.load_config`. Commands import their
implementation lazily so `dreamer4 --help` stays fast.
"""

from __future__ import annotations

import argparse
import sys

from dreamer4.config import PROFILES, ConfigError, dump_yaml, load_config


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="small", choices=PROFILES)
    p.add_argument("--config", action="append", default=[], metavar="FILE", help="YAML overlay")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted config overrides")


def _config(args: argparse.Namespace):
    return load_config(args.profile, args.config, args.overrides)


def _cmd_config_show(args):
    print(dump_yaml(_config(args)), end="")


def _cmd_data_collect(args):
    from dreamer4.data.collect import collect

    collect(_config(args), out=args.out, domain=args.domain)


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


def _cmd_encode(args):
    from dreamer4.train.encode import encode_dataset

    encode_dataset(_config(args), run_dir=args.run_dir, data_dir=args.data, out=args.out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dreamer4", description=__doc__.splitlines()[0])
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

    enc = sub.add_parser("encode", help="cache a dataset's tokenizer latents")
    _add_common(enc)
    enc.add_argument("--run-dir", default=None, help="tokenizer run folder")
    enc.add_argument("--data", default=None)
    enc.add_argument("--out", default=None)
    enc.set_defaults(func=_cmd_encode)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except ConfigError as e:
        print(f"dreamer4: config error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
