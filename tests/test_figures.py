"""Figure scripts and results notebooks on small synthetic result files.

The result files are written by the experiment modules' own writers (`cascade.make_record`,
`windows.summarise`, `actgen.write_frames` / `measured_protocol`, `diamond.summarize` / `write_tables`)
at the smoke profile, in the exact layout a real run leaves, so the figures' loaders (current
results only) and plots run end to end without training anything. Checked: every script writes
PNG + PDF, a missing or stale input exits 2 naming the command that makes it, a notebook executes
headless and shows our numbers beside the paper's, and the paper's tab:inference transcription.
"""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from dreamer4.config import REPO_ROOT
from dreamer4.io import atomic_write_json

PROFILE = "smoke"
TEX = REPO_ROOT.parent / "shared" / "paper" / "dreamer4.tex"
FIGURES = ("fig_nfe", "fig_actgen", "fig_rl", "fig_rlabl", "fig_openl")


# --------------------------------------------------------------------------- synthetic results


def write_cascade(root: Path) -> None:
    """`ablations` (every row) and `nfe` (two rows × the K sweep) at smoke."""
    from dreamer4.experiments.cascade import check_metrics, make_record
    from dreamer4.experiments.results import seed_path
    from dreamer4.experiments.resolve import resolve
    from dreamer4.experiments.spec import load_spec

    spec = load_spec(REPO_ROOT / "ablations" / "cascade.yaml")
    for i, row in enumerate(resolve(spec, PROFILE, check=False)):
        for seed in row.seeds:
            m = {"train_step_s": 0.5 / (1 + i), "fps": 2.0 + 3 * i + seed, "fvd": 900.0 / (1 + 0.2 * i) + seed,
                 "fvd_chunks": 2, "fvd_extractor": "i3d:fp32", "kvd": 5.0 / (1 + i), "kvd_chunks": 2,
                 "fps_spread": 0.1, "device": "cpu", "threads": 1,
                 "fps_detail": {"steps": row.config.sampling.steps, "device": "cpu", "threads": 1},
                 "train": {"params": 40_000 + 1000 * i}, "tokenizer": {"params": 25_000}}
            seeded = row.at_seed(seed)
            check_metrics(m, spec, seeded)
            atomic_write_json(seed_path(root, spec, PROFILE, row.id, seed),
                              make_record(spec, PROFILE, seeded, m, 1.0, seed=seed))
    spec = load_spec(REPO_ROOT / "ablations" / "nfe.yaml")
    for row in resolve(spec, PROFILE, check=False):
        shortcut = row.id == "shortcut_forcing"
        for seed in row.seeds:
            sweep = [{"value": k, "fvd": (300 + 400 / k) if shortcut else (250 + 3000 / k) + seed, "fvd_spread": 20.0,
                      "fvd_chunks": 2, "fvd_extractor": "i3d:fp32", "fps": 64.0 / k} for k in spec.sweep.values]
            m = {"train_step_s": 0.3, "sweep": sweep}
            seeded = row.at_seed(seed)
            check_metrics(m, spec, seeded)
            atomic_write_json(seed_path(root, spec, PROFILE, row.id, seed),
                              make_record(spec, PROFILE, seeded, m, 1.0, seed=seed))


def _scene(rng, T: int, size: int = 32) -> np.ndarray:
    """A little video: a coloured ground with a few blocks and a square that moves."""
    ground = np.empty((size, size, 3), np.uint8)
    ground[:] = rng.integers(40, 200, 3)
    for _ in range(4):
        y, x = rng.integers(0, size - 6, 2)
        ground[y:y + 6, x:x + 6] = rng.integers(0, 255, 3)
    frames = np.repeat(ground[None], T, 0)
    y, x = rng.integers(4, size - 8, 2)
    for t in range(T):
        yy, xx = (y + t // 2) % (size - 4), (x + t) % (size - 4)
        frames[t, yy:yy + 4, xx:xx + 4] = (250, 250, 250)
    return frames


def write_actgen(root: Path) -> None:
    """Every row of `ablations/actgen.yaml` with per-window scores from synthetic frames; each model's
    generations are the recorded frames plus noise that shrinks with its labels (reproduced gaps)."""
    from dreamer4.experiments import actgen as A
    from dreamer4.experiments.cascade import make_record, result_path
    from dreamer4.experiments.windows import Windows, summarise  # actgen: one model per row

    spec = A.load_actgen_spec()
    protocol = spec.protocol_at(PROFILE)
    rows = A.resolve_actgen(spec, PROFILE, check=False)
    C = A.measured_protocol(protocol, rows[0], spec)["context"]
    H, n = protocol["horizon"], protocol["windows"]
    rng = np.random.default_rng(0)
    domain = ["overworld"] * n + ["nether"] * n
    image = np.stack([_scene(rng, C + H) for _ in domain])
    if_nether = np.array([d == "nether" for d in domain])[:, None, None, None, None]
    win = Windows(context=C, horizon=H, domain=domain, ids=[f"{d}_ep{i % n}.npz@{3 * i}" for i, d in enumerate(domain)],
                    z=np.zeros((len(domain), C + H, 1, 1), np.float32), image=image,
                    action=rng.integers(0, 17, (len(domain), C + H)), mask=np.ones((len(domain), C + H), bool))
    noise = {"actions_0h": 60, "actions_10h": 40, "actions_100h": 30, "actions_1000h": 24, "actions_all": 20,
             "overworld_only": 22}
    base = rng.normal(0, 1, image[:, C:].shape)
    ceiling = {d: v for d, v in summarise([image[:, C:]], win).items()}
    for row in rows:
        sigma = noise[row.id] + (12 * if_nether if row.id == "overworld_only" else 0)
        pixels = np.clip(image[:, C:] + sigma * base, 0, 255).astype(np.uint8)
        domains = summarise([pixels], win)
        labelled = 0 if row.id == "actions_0h" else {"actions_10h": 1, "actions_100h": 1, "actions_1000h": 4}.get(row.id, 9)
        labels = {"frac_nominal": row.config.loader.action_label_frac,
                  "domains_nominal": list(row.config.loader.action_label_domains or ("overworld", "nether")),
                  "episodes": labelled, "train_episodes": 9, "eligible_episodes": 9, "frames": 40 * labelled,
                  "train_frames": 360, "frac_realised": labelled / 9, "by_domain": {"overworld": labelled, "nether": 0},
                  "files": [f"ep{i}.npz" for i in range(labelled)]}
        m = {"psnr": float(np.mean([v for d in domains.values() for v in d["psnr_per_window"]])),
             "ssim": float(np.mean([v for d in domains.values() for v in d["ssim_per_window"]])),
             "domains": domains, "eval_actions": labelled > 0, "labels": labels,
             "ceiling": {d: {k: v[k] for k in ("psnr", "ssim", "windows")} for d, v in ceiling.items()},
             "train": {"steps": 4, "params": 40_000}, "tokenizer": {"params": 25_000}, "device": "cpu"}
        A.write_frames(A.frames_path(root, spec.spec, PROFILE, row.id), win, pixels, row.config, labelled > 0)
        record = make_record(spec.spec, PROFILE, row, m, 1.0)
        record["protocol"] = A.measured_protocol(protocol, row, spec)
        atomic_write_json(result_path(root, spec.spec, PROFILE, row.id), record)


def write_diamond(root: Path) -> None:
    """Every row of `ablations/diamond.yaml`: episodes that climb the milestone ladder with a
    per-agent probability per rung, summarised and tabulated by the harness's own functions."""
    from dreamer4.records import run_record
    from dreamer4.envs.tasks import MILESTONES
    from dreamer4.experiments import diamond as D
    from dreamer4.experiments import diamond_report as R
    from dreamer4.experiments import diamond_spec as S

    spec = S.load_spec()
    more = ["diamond.episodes=40"]  # enough for intervals that say something in the figures
    base = S.row_config(spec, None, PROFILE, more)
    d = base.diamond
    seeds = [d.seed + i for i in range(d.episodes)]
    skill = {"random": 0.2, "contractor": 0.95, "bc_notask": 0.5, "bc": 0.6, "wm_bc_notask": 0.65, "wm_bc": 0.75,
             "dreamer4": 0.85}
    rng = np.random.default_rng(1)
    out, results = root / "diamond" / PROFILE, {}
    for r in spec.rows:
        episodes = []
        for s in seeds:
            t, alive, ms = 0, True, {}
            for m in MILESTONES:
                if not m.mapped:
                    ms[m.name] = None
                    continue
                alive = alive and rng.random() < skill.get(r.id, 0.7)  # A/B rows: a middling agent
                t += int(rng.integers(5, 40))
                ms[m.name] = t if alive else None
            episodes.append({"seed": s, "length": d.steps, "died": False, "milestones": ms, "achievements": {},
                             "prompts": [], "rung": 0, "ladder_finished": False})
        cfg = S.row_config(spec, r, PROFILE, more)
        record = run_record(cfg, experiment="diamond")
        record.update({"row": r.id, "name": r.name, "kind": r.kind, "paper_column": r.paper, "spec": str(spec.path),
                       "spec_version": spec.version, "checkpoint": None, "checkpoint_sha256": None,
                       "protocol": {"episodes": len(seeds), "steps": d.steps, "seeds": [seeds[0], seeds[-1]],
                                    "envs": d.envs, "domain": base.env.domain, "sample": d.sample,
                                    "min_success": d.min_success, "time_unit": "env steps",
                                    "ladder": "envs.tasks.PROMPT_LADDER"},
                       "wall_s": 1.0, **D.summarize(episodes, d.min_success), "episodes_detail": episodes})
        atomic_write_json(out / f"{r.id}.json", record)
        results[r.id] = record
    R.write_tables(spec, results, base, out)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    write_cascade(root)
    write_actgen(root)
    write_diamond(root)
    return root


# --------------------------------------------------------------------------- figures


@pytest.mark.parametrize("name", FIGURES + ("tab_inference",))
def test_script_writes_its_outputs(results, tmp_path, name):
    import importlib

    module = importlib.import_module(f"paper_figs.{name}")
    assert module.main(["--profile", PROFILE, "--results", str(results), "--out", str(tmp_path)]) == 0
    exts = ("md", "tex", "csv") if name.startswith("tab_") else ("png", "pdf")
    for ext in exts:
        path = tmp_path / PROFILE / f"{name}.{ext}"
        assert path.is_file() and path.stat().st_size > 500, path
    if name == "tab_inference":
        md = (tmp_path / PROFILE / "tab_inference.md").read_text()
        assert "+ More spatial tokens (N_z=256) (final design)" in md and "| paper: Dreamer 4 | 2B |" in md
        assert "65.0K (25.0K + 40.0K)" in md and "CPU, 1 thread" in md


def test_missing_or_stale_input_names_the_command(results, tmp_path, capsys):
    from paper_figs import fig_actgen, fig_nfe, fig_openl, fig_rl

    empty = ["--profile", PROFILE, "--results", str(tmp_path / "none"), "--out", str(tmp_path)]
    for module, command in ((fig_nfe, "`make figure-nfe PROFILE=smoke`"),
                            (fig_actgen, "`make table-actgen PROFILE=smoke`"),
                            (fig_rl, "`make table-diamond PROFILE=smoke`")):
        assert module.main(empty) == 2
        err = capsys.readouterr().err
        assert "not found" in err and command in err, err
    # a stale result (another config) is not plotted either
    (tmp_path / "stale").mkdir()
    import shutil

    shutil.copytree(results / "nfe", tmp_path / "stale" / "nfe")
    for path in (tmp_path / "stale" / "nfe" / PROFILE / "diffusion_forcing").glob("seed*.json"):
        rec = json.loads(path.read_text())
        rec["config_hash"] = "0" * 12
        path.write_text(json.dumps(rec))
    assert fig_nfe.main(["--profile", PROFILE, "--results", str(tmp_path / "stale"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "diffusion_forcing/seed0.json not current (seeds 0, 1: config changed" in err
    # frames that do not belong to the current result
    shutil.copytree(results / "actgen", tmp_path / "stale" / "actgen")
    side = tmp_path / "stale" / "actgen" / PROFILE / "frames" / "actions_0h.json"
    info = json.loads(side.read_text())
    side.write_text(json.dumps({**info, "config_hash": "f" * 12}))
    assert fig_openl.main(["--profile", PROFILE, "--results", str(tmp_path / "stale"), "--out", str(tmp_path)]) == 2
    assert "is not from the current result of actions_0h" in capsys.readouterr().err


def test_actgen_figure_plots_rel_only_for_a_reproduced_gap(results):
    """fig:actgen uses the table's scores (`relative_scores` at the protocol's level): a reproduced
    gap gives points with intervals; otherwise the panel names the gap's verdict and interval."""
    from dreamer4.experiments.actgen_report import relative_scores
    from paper_figs import fig_actgen

    data = fig_actgen.load(results, PROFILE)
    for panel in data["panels"]:
        for s in panel["scores"].values():
            assert s["gap_verdict"] == "reproduced" and s["level"] == data["protocol"]["level"]
            assert all(e["rel_low"] <= e["rel"] <= e["rel_high"] for e in s["rows"].values())
    assert fig_actgen._undefined_note(data["panels"][0]["scores"]) == ""
    base = np.linspace(10.0, 20.0, 16)
    worse = relative_scores({"z": base, "f": base - 1.0 + 0.1 * np.sin(base)}, "z", "f", resamples=200)
    note = fig_actgen._undefined_note({"psnr": worse})
    assert note.startswith("PSNR: gap contradicted (-") and note.endswith("]): rel. undefined")


def test_frames_file_round_trip(results):
    from dreamer4.experiments.actgen import FRAMES_FORMAT

    path = results / "actgen" / PROFILE / "frames" / "actions_all.npz"
    info = json.loads(path.with_suffix(".json").read_text())
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    assert info["format"] == FRAMES_FORMAT and [w["domain"] for w in info["windows"]] == ["overworld"] * 2 + ["nether"] * 2
    assert {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()} == info["arrays"]
    assert arrays["generated"].dtype == np.uint8 and arrays["truth"].shape == arrays["generated"].shape
    assert arrays["action"].shape == arrays["truth"].shape[:2] and info["action_names"][0] == "noop"


# --------------------------------------------------------------------------- notebooks and paper values


def test_notebook_executes_headless_with_paper_columns(results, tmp_path):
    from paper_figs import make_notebooks as NB

    nb = NB.execute(NB.build("actgen", profile=PROFILE, results=str(results)))
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors[0].get("evalue")
    text = "\n".join(o.get("text", "") + json.dumps(o.get("data", {}).get("text/markdown", ""))
                     for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) == 2  # fig:actgen and the rollout strip
    assert "Paper PSNR rel." in text and "missing:" not in text
    assert "machine: CPU" in text and "protocol" in text


def test_paper_inference_table_is_the_texs():
    from paper_figs.tab_inference import PAPER_TAB_INFERENCE

    if not TEX.is_file():
        pytest.skip("paper source not available")
    tex = TEX.read_text()
    body = tex[:tex.index(r"\label{tab:inference}")].rsplit(r"\midrule", 2)
    lines = [line for part in body[1:] for line in part.split(r"\bottomrule")[0].strip().splitlines()]
    rows = {}
    for line in lines:
        cells = [c.strip() for c in line.rstrip("\\ ").split("&")]
        rows[cells[0].replace(r"\method", "Dreamer 4")] = [
            re.sub(r"\\o|\\llap\{\$\\sim\$\}|\$\\times\$", lambda m: "×" if "times" in m.group() else "", c)
            for c in cells[1:5]]
    ours = {name: [p or "---", res, ctx.replace(" ", ""), fps.lstrip("~")] for name, p, res, ctx, fps in PAPER_TAB_INFERENCE}
    assert ours == {k: [v[0], v[1], v[2], v[3].strip()] for k, v in rows.items()}
