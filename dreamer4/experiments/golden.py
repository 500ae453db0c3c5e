"""The golden world model (`make golden-model`, `dreamer4 golden train`): the recipe in
`recipes/golden.yaml`, trained stage by stage, scored on the holdout of each domain, and exported as the
bundle the suite ships (`checkpoints/<profile>/`, `dreamer4.world_model`).

Stages (each resumable; a finished one is skipped — the training functions keep their own
checkpoints and `results.json`):
1. data: contractor episodes of every recipe domain into one folder (`collect`, per domain);
2. tokenizer: one tokenizer on all of it, at the recipe's first seed — every dynamics seed shares it
   (seeds of the recipe are dynamics seeds: `make golden-seeds`, which takes the shipped bundle's
   tokenizer where it is this stage's: `--tokenizer-from`);
3. latents: the dataset encoded by that tokenizer;
4. pretrain: dynamics with the `pretrain` overrides (diffusion forcing), `seed=S`;
5. finetune: the same model continued with the `finetune` overrides (shortcut forcing), from the
   pretrained weights (`train_dynamics(init_from=...)`); its config is the exported model's;
6. eval: `evaluate_dynamics` per domain and per `eval` mode (sampled at the play settings, mean
   prediction) → `results/dynamics/<profile>/golden/seed<S>/<domain>-<mode>/rollouts.{json,md}`;
7. export (`--export DIR`, the shipped bundle for seed 0): weights + cards carrying the recipe,
   its hash, both training stages, the scores of step 6 with their sampler settings, the data
   checksum and the recipe's departures from the paper (ids of docs/departures.yaml, with their text).

Controls (`controls:` in the recipe, `--control NAME`): the same seed trained with a few more overrides
on both dynamics stages — `no_actions` hides every action (`loader.action_label_frac=0`), the
issue's "actions matter" control — into `seed<S>-<NAME>/` beside the seed's own runs and results, never
exported. It is scored on the same windows with the same generation seeds, without actions where it never
saw one (`rollouts.with_actions`), so its `psnr_per_window` pairs with the seed's window by window.

Why a recipe file rather than a profile: the golden model is one trained artefact with stages that
override different sections (the tokenizer's steps are not the dynamics'), and its card must point at
one versioned description of how it was made.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from dreamer4.config import REPO_ROOT, Config
from dreamer4.config_load import load_config
from dreamer4.errors import ConfigError

RECIPE = REPO_ROOT / "recipes" / "golden.yaml"
RECIPE_KEYS = {"version", "profile", "base", "domains", "tokenizer", "pretrain", "finetune", "eval", "protocol",
               "seeds", "departures", "controls"}
# `evaluate_dynamics`'s holdout protocol (docs/dynamics.md "Quality"); a recipe's `protocol` may change it.
PROTOCOL = {"windows": 128, "context": 8, "horizon": 16, "long_windows": 8, "long_frames": 128}
DEPARTURES = REPO_ROOT / "docs" / "departures.yaml"


@dataclass(frozen=True)
class Recipe:
    path: Path
    raw: dict
    sha256: str

    def config(self, *stages: str, seed: int | None = None, extra: tuple[str, ...] = (),
               control: str | None = None) -> Config:
        """The profile config with `base`, then each named stage's overrides, then `seed=S`, then the
        `control`'s overrides, then `extra`."""
        overrides = list(self.raw.get("base") or [])
        for stage in stages:
            overrides += list(self.raw[stage] if stage in self.raw else self.raw["eval"][stage])
        if seed is not None:  # init, generation noise and data order: independent seeds
            overrides += [f"seed={seed}", f"loader.seed={seed}"]
        if control is not None:
            overrides += list(self.controls[control])
        return load_config(self.raw["profile"], overrides=[*overrides, *extra])

    @property
    def controls(self) -> dict[str, list[str]]:
        return dict(self.raw.get("controls") or {})

    @property
    def seeds(self) -> list[int]:
        return list(self.raw["seeds"])

    @property
    def domains(self) -> list[str]:
        return list(self.raw["domains"])

    @property
    def protocol(self) -> dict:
        return {**PROTOCOL, **(self.raw.get("protocol") or {})}


def load_recipe(path: str | Path = RECIPE) -> Recipe:
    path = Path(path)
    try:
        text = path.read_text()
        raw = yaml.safe_load(text)
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"recipe {str(path)!r} is not readable YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"recipe {str(path)!r} must be a mapping of {sorted(RECIPE_KEYS)}")
    unknown = sorted(set(raw) - RECIPE_KEYS)
    missing = sorted({"profile", "domains", "tokenizer", "pretrain", "finetune", "eval", "seeds"} - set(raw))
    if unknown or missing:
        raise ConfigError(f"recipe {str(path)!r}: " + "; ".join(
            ([f"unknown keys {unknown}"] if unknown else []) + ([f"missing keys {missing}"] if missing else [])))
    seeds = raw["seeds"]
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                           for s in seeds):
        raise ConfigError(f"recipe {str(path)!r}: seeds must be a non-empty list of integers, got {seeds!r}")
    recipe = Recipe(path=path, raw=raw, sha256=hashlib.sha256(text.encode()).hexdigest())
    controls = raw.get("controls") or {}
    if not isinstance(controls, dict) or not all(
            isinstance(k, str) and isinstance(v, list) and v and all(isinstance(o, str) for o in v)
            for k, v in controls.items()):
        raise ConfigError(f"recipe {str(path)!r}: controls must map names to non-empty lists of overrides, "
                          f"got {controls!r}")
    for stage in ("tokenizer", "pretrain", "finetune", *raw["eval"]):
        recipe.config(stage, seed=seeds[0])  # every stage resolves: one-line ConfigError otherwise
    for name in controls:
        recipe.config("pretrain", seed=seeds[0], control=name)
    bad = sorted(set(recipe.protocol) - set(PROTOCOL))
    if bad or not all(isinstance(v, int) and v > 0 for v in recipe.protocol.values()):
        raise ConfigError(f"recipe {str(path)!r}: protocol takes positive integers for {sorted(PROTOCOL)}, "
                          f"got {raw.get('protocol')!r}")
    departure_texts(raw.get("departures") or [])
    return recipe


def departure_texts(ids: list[str]) -> list[dict]:
    """{id, what} of each departure id, read from docs/departures.yaml (unknown ids are an error)."""
    entries = {d["id"]: d for d in yaml.safe_load(DEPARTURES.read_text())["departures"]}
    unknown = [i for i in ids if i not in entries]
    if unknown:
        raise ConfigError(f"recipe departures {unknown} are not ids of {DEPARTURES.relative_to(REPO_ROOT)}")
    return [{"id": i, "what": entries[i]["what"]} for i in ids]


class Paths:
    """Where each stage of one seed lives (runs under the recipe's `runs_dir`)."""

    def __init__(self, recipe: Recipe, seed: int, results: Path, control: str | None = None):
        cfg = recipe.config("tokenizer")
        self.data = cfg.path(cfg.data_dir)
        runs = cfg.path(cfg.runs_dir)
        self.tokenizer, self.latents = runs / "tokenizer", runs / "latents"
        name = f"seed{seed}" if control is None else f"seed{seed}-{control}"
        self.pretrain, self.finetune = runs / name / "pretrain", runs / name / "finetune"
        self.results = results / "dynamics" / cfg.profile / "golden" / name


def _log(msg: str) -> None:
    print(f"[golden] {msg}", flush=True)


def _trained(run_dir: Path, cfg: Config) -> bool:
    from dreamer4.records import config_hash

    path = run_dir / "results.json"
    return (path.is_file() and (run_dir / "checkpoints" / "last.pt").is_file()
            and json.loads(path.read_text()).get("config_hash") == config_hash(cfg))


def reuse_tokenizer(bundle: Path, paths: Paths, cfg: Config) -> bool:
    """Unpack a bundle's tokenizer as this recipe's tokenizer run when it is that stage's model: the
    same config hash, trained on data of the same checksum. Seeds trained later (`make golden-seeds`)
    then share the shipped model's tokenizer on any machine, and a fresh machine skips its training."""
    from dreamer4.data.episodes import Dataset
    from dreamer4.experiments.measure import dataset_checksum
    from dreamer4.io import atomic_write_json
    from dreamer4.records import config_hash
    from dreamer4.world_model import load_tokenizer_part, unpack_run

    module, _, card = load_tokenizer_part(bundle, cfg.profile)
    want = {"config hash": config_hash(cfg), "data checksum": dataset_checksum(Dataset.open(paths.data))}
    have = {"config hash": card.get("config_hash"), "data checksum": card.get("data_checksum")}
    if have != want:
        _log(f"tokenizer of {str(bundle)!r} not reused: " + "; ".join(
            f"{k} {have[k]!r} ≠ the recipe's {want[k]!r}" for k in want if have[k] != want[k]))
        return False
    unpack_run(paths.tokenizer, cfg, module, card["steps"])
    atomic_write_json(paths.tokenizer / "results.json", {
        "config_hash": card["config_hash"], "steps": card["steps"], "train_time_s": card.get("train_time_s"),
        "provenance": (card.get("trained") or {}).get("provenance"),
        "unpacked_from": {"bundle": str(bundle), "sha256": card["sha256"]}})
    _log(f"tokenizer ← {str(bundle)!r} (config hash {card['config_hash']}, sha256 {card['sha256'][:12]})")
    return True


def shared_stages(recipe: Recipe, tokenizer_from: str | Path | None = None) -> Paths:
    """Data (every domain), tokenizer and latents, at the recipe's first seed. `tokenizer_from`: a
    bundle whose tokenizer is used instead of training one, if it is this stage's (`reuse_tokenizer`)."""
    from dreamer4.data.collect import collect
    from dreamer4.train.encode import encode_dataset
    from dreamer4.train.tokenizer import train_tokenizer

    paths = Paths(recipe, recipe.seeds[0], Path("results"))
    tok_cfg = recipe.config("tokenizer", seed=recipe.seeds[0])
    for domain in recipe.domains:
        _log(f"data: {domain} → {paths.data}")
        collect(tok_cfg, out=paths.data, domain=domain)
    t0 = time.perf_counter()
    if not _trained(paths.tokenizer, tok_cfg) and tokenizer_from is not None:
        reuse_tokenizer(Path(tokenizer_from), paths, tok_cfg)
    if not _trained(paths.tokenizer, tok_cfg):
        _log(f"tokenizer → {paths.tokenizer}")
        train_tokenizer(tok_cfg, run_dir=paths.tokenizer, data_dir=paths.data)
    _log(f"latents → {paths.latents} ({time.perf_counter() - t0:.0f}s so far)")
    encode_dataset(tok_cfg, run_dir=paths.tokenizer, data_dir=paths.data, out=paths.latents)
    return paths


def train_seed(recipe: Recipe, seed: int, results: Path = Path("results"), control: str | None = None) -> Paths:
    """Pretrain then finetune one dynamics seed (of a control, if named) on the shared stages' latents."""
    from dreamer4.train.dynamics import train_dynamics

    paths = Paths(recipe, seed, results, control)
    pre_cfg = recipe.config("pretrain", seed=seed, control=control)
    if not _trained(paths.pretrain, pre_cfg):
        _log(f"seed {seed}: pretrain → {paths.pretrain}")
        train_dynamics(pre_cfg, run_dir=paths.pretrain, latents_dir=paths.latents, data_dir=paths.data)
    fine_cfg = recipe.config("finetune", seed=seed, control=control)
    if not _trained(paths.finetune, fine_cfg):
        _log(f"seed {seed}: finetune → {paths.finetune}")
        train_dynamics(fine_cfg, run_dir=paths.finetune, latents_dir=paths.latents, data_dir=paths.data,
                       init_from=paths.pretrain / "checkpoints" / "last.pt")
    return paths


def eval_seed(recipe: Recipe, seed: int, paths: Paths, control: str | None = None) -> dict:
    """Every domain × eval mode of one seed; returns {"<domain>-<mode>": summary}."""
    from dreamer4.experiments.rollouts import evaluate_dynamics

    scores = {}
    for domain in recipe.domains:
        for mode in recipe.raw["eval"]:
            cfg = recipe.config("finetune", mode, seed=seed, extra=(f"env.domain={domain}",), control=control)
            out = paths.results / f"{domain}-{mode}"
            path = out / "rollouts.json"
            record = json.loads(path.read_text()) if path.is_file() else None
            if record is None or record["provenance"].get("dynamics", {}).get("checkpoint_sha256") != _sha256(
                    paths.finetune / "checkpoints" / "last.pt"):
                _log(f"seed {seed}: eval {domain} {mode} → {out}")
                record = evaluate_dynamics(cfg, paths.tokenizer, paths.finetune, paths.latents, paths.data, out,
                                           **recipe.protocol)
            scores[f"{domain}-{mode}"] = summary(record, cfg)
    return scores


def _sha256(path: Path) -> str | None:
    from dreamer4.world_model import sha256_file

    return sha256_file(path) if path.is_file() else None


def summary(record: dict, cfg: Config) -> dict:
    """The card's view of one rollouts.json: sampler settings and the headline scores."""
    c, lr = record["continuation"], record["long_rollout"]
    return {"sampler": {"steps": cfg.sampling.steps, "mean": cfg.sampling.mean,
                        "context_signal": cfg.sampling.context_signal},
            "windows": c["windows"], "context": c["context"], "horizon": c["horizon"],
            "psnr": c["model"]["psnr"], "ssim": c["model"]["ssim"],
            "copy_psnr": c["copy_last_frame"]["psnr"], "ceiling_psnr": c["tokenizer_ceiling"]["psnr"],
            "psnr_gain_db": c["psnr_gain_db"], "psnr_gain_ci95": c["psnr_gain_ci95"],
            "long_rollout_bounded": lr["bounded"]}


def export(recipe: Recipe, seed: int, paths: Paths, scores: dict, out: Path) -> dict:
    """The shipped bundle of one seed: weights + cards (`dreamer4.world_model.export_world_model`)."""
    from dreamer4.data.episodes import Dataset
    from dreamer4.experiments.measure import dataset_checksum
    from dreamer4.world_model import export_world_model

    data = dataset_checksum(Dataset.open(paths.data))
    where = recipe.path.resolve()
    recipe_info = {"file": str(where.relative_to(REPO_ROOT) if where.is_relative_to(REPO_ROOT) else where), "sha256": recipe.sha256, "seed": seed,
                   "departures": departure_texts(recipe.raw.get("departures") or [])}
    pre = json.loads((paths.pretrain / "results.json").read_text())
    common = {"description": f"golden {recipe.raw['profile']} world model, recipe seed {seed}",
              "recipe": recipe_info, "data_checksum": data, "domains": recipe.domains}
    extra = {"tokenizer": common,
             "dynamics": {**common, "scores": scores,
                          "stages": {"pretrain": {k: pre.get(k) for k in ("config_hash", "steps", "train_time_s")},
                                     "finetune": str(paths.finetune)}}}
    return export_world_model(paths.tokenizer, paths.finetune, out, card_extra=extra)


def run(recipe_path: str | Path = RECIPE, seeds: list[int] | None = None, export_to: str | Path | None = None,
        results: str | Path = "results", control: str | None = None,
        tokenizer_from: str | Path | None = None) -> dict:
    """`dreamer4 golden train`: shared stages, then each seed (train, eval); export the first.
    `control`: train and score that control of each seed instead (never exported).
    `tokenizer_from`: a bundle whose tokenizer stands in for training one (`reuse_tokenizer`)."""
    recipe = load_recipe(recipe_path)
    if control is not None and control not in recipe.controls:
        raise ConfigError(f"recipe {str(recipe.path)!r} has no control {control!r} "
                          f"(its controls: {sorted(recipe.controls) or 'none'})")
    if control is not None and export_to is not None:
        raise ConfigError(f"--control {control} is never exported: drop --export")
    seeds = recipe.seeds[:1] if seeds is None else seeds
    t0 = time.perf_counter()
    shared_stages(recipe, tokenizer_from)
    _log(f"shared stages done in {time.perf_counter() - t0:.0f}s")
    out = {}
    for seed in seeds:
        t1 = time.perf_counter()
        paths = train_seed(recipe, seed, Path(results), control)
        out[seed] = eval_seed(recipe, seed, paths, control)
        _log(f"seed {seed}{'' if control is None else ' ' + control}: trained and scored in {time.perf_counter() - t1:.0f}s: " + "; ".join(
            f"{k} {v['psnr']:.2f} dB vs copy {v['copy_psnr']:.2f} (gain {v['psnr_gain_db']:+.2f} "
            f"[{v['psnr_gain_ci95'][0]:+.2f}, {v['psnr_gain_ci95'][1]:+.2f}])" for k, v in out[seed].items()))
        if export_to is not None and seed == seeds[0]:
            export(recipe, seed, paths, out[seed], Path(export_to))
            _log(f"seed {seed}: exported → {export_to}")
    from dreamer4.report.golden import load_runs, write_table

    if any(c is None for _, c in load_runs(results, recipe.raw["profile"])):
        _log(f"done in {time.perf_counter() - t0:.0f}s; seeds table → {write_table(results, recipe.raw['profile'])}")
    else:  # only a control under this root (e.g. --results outside the checkout): its seed is scored elsewhere
        _log(f"done in {time.perf_counter() - t0:.0f}s; no seeds table: {results} holds no scored seed beside the control")
    return out


def add_parser(sub) -> None:
    p = sub.add_parser("golden", help="the golden world model (recipes/golden.yaml)").add_subparsers(
        dest="sub", required=True)
    t = p.add_parser("train", help="data, tokenizer, latents, then each seed's dynamics and scores (resumable)")
    t.add_argument("--recipe", default=str(RECIPE), help="recipe file (default: recipes/golden.yaml)")
    t.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                   help="dynamics seeds (default: the recipe's first)")
    t.add_argument("--export", default=None, metavar="DIR", help="write the first seed's bundle here")
    t.add_argument("--results", default="results", help="results root (default: %(default)s)")
    t.add_argument("--control", default=None, metavar="NAME",
                   help="train and score the recipe's control NAME of each seed instead (e.g. no_actions)")
    t.add_argument("--tokenizer-from", default=None, metavar="BUNDLE",
                   help="use this bundle's tokenizer (e.g. checkpoints/small) when no tokenizer is trained yet and "
                        "it is the recipe's (same config hash and data checksum); else train one")
    t.set_defaults(func=lambda a: run(a.recipe, a.seeds, a.export, a.results, a.control, a.tokenizer_from))
    tab = p.add_parser("table", help="every scored seed and control: gains over seeds, controls paired by window")
    tab.add_argument("--profile", default="small")
    tab.add_argument("--results", default="results", help="results root (default: %(default)s)")
    tab.set_defaults(func=lambda a: print(_table(a.results, a.profile)))


def _table(results: str, profile: str) -> str:
    from dreamer4.report.golden import write_table

    return write_table(results, profile).read_text()
