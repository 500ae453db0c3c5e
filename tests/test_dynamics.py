"""Dynamics model: token layout, action encoding, agent isolation, single images, sizes."""

import shutil

import pytest
import torch

from dreamer4.actions import ACTION_SPACES, ActionEncoder, get_action_space, step_action
from dreamer4.config import DynamicsConfig, TransformerConfig
from dreamer4.config_load import load_config
from dreamer4.errors import ConfigError
from dreamer4.dynamics import DynamicsModel

NB, DB = 8, 8
TINY = TransformerConfig(width=32, depth=2, heads=2, kv_heads=1, temporal_every=2, temporal_mode="time",
                         context=4, softcap=None)


def tiny(**kw):
    torch.manual_seed(0)
    args = dict(latent_tokens=NB, latent_dim=DB, k_max=64, spatial_tokens=4, registers=2, transformer=TINY)
    args.update(kw)
    model = DynamicsModel(**args).eval()
    with torch.no_grad():  # the zero-initialised head would hide every dependence
        model.spatial_out.weight.normal_(0, 0.2)
    return model


def inputs(B=3, T=5, seed=0, space="crafter"):
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(B, T, NB, DB, generator=g) * 2 - 1
    tau = torch.randint(0, 64, (B, T), generator=g) / 64
    d = 1 / 2 ** torch.randint(0, 7, (B, T), generator=g).float()
    if space == "crafter":
        a = torch.randint(0, 17, (B, T), generator=g)
    else:
        a = {"keys": torch.randint(0, 2, (B, T, 23), generator=g), "mouse": torch.randint(0, 121, (B, T), generator=g)}
    return z, tau, d, a, torch.ones(B, T, dtype=torch.bool)


def test_config_action_spaces_match_the_registry():
    import typing
    hint = typing.get_type_hints(DynamicsConfig)["action_space"]
    assert set(typing.get_args(hint)) == set(ACTION_SPACES)


@pytest.mark.parametrize("space", ["crafter", "keyboard_mouse"])
def test_forward_shapes_for_both_action_spaces(space):
    model = tiny(action_space=space, action_tokens=2)
    z, tau, d, a, m = inputs(space=space)
    out = model(z, tau, d, a, m)
    assert out.pred.shape == z.shape and out.agent is None
    assert model.layout.names == ("action", "shortcut", "register", "spatial")
    assert model.tokens_per_frame == 2 + 1 + 2 + 4


def test_keyboard_mouse_space_is_the_papers():
    space = get_action_space("keyboard_mouse")
    kinds = {c.name: (c.kind, c.size) for c in space.components}
    assert kinds == {"keys": ("binary", 23), "mouse": ("categorical", 121)}
    assert [(c.kind, c.size) for c in get_action_space("crafter").components] == [("categorical", 17)]


def test_action_encoder_math():
    torch.manual_seed(0)
    space = get_action_space("keyboard_mouse")
    enc = ActionEncoder(space, tokens=2, width=8)
    keys = torch.randint(0, 2, (2, 3, 23))
    mouse = torch.randint(0, 121, (2, 3))
    mask = torch.tensor([[True, False, True], [False, True, True]])
    out = enc({"keys": keys, "mouse": mouse}, mask, (2, 3))
    assert out.shape == (2, 3, 2, 8)
    learned = enc.learned
    for b in range(2):
        for t in range(3):
            if not mask[b, t]:
                expected = learned  # unlabeled: only the learned embedding
            else:
                rows = 2 * torch.arange(23) + keys[b, t]
                e = enc.encoder("keys").weight[rows].sum(0) + enc.encoder("mouse").weight[mouse[b, t]]
                expected = learned + e.view(2, 8)
            torch.testing.assert_close(out[b, t], expected)
    # continuous components are linearly projected
    cont = ActionEncoder(get_action_space("continuous7"), tokens=1, width=8)
    x = torch.randn(2, 3, 7)
    lin = cont.encoder("delta")
    torch.testing.assert_close(cont(x, None, (2, 3)), cont.learned + (x @ lin.weight.T + lin.bias)[..., None, :])
    # None = every step unlabeled
    torch.testing.assert_close(cont(None, None, (2, 3)), cont.learned.expand(2, 3, 1, 8))


def test_unlabeled_steps_ignore_their_values():
    model = tiny()
    z, tau, d, a, m = inputs()
    m[:, 2] = False
    b = a.clone()
    b[:, 2] = 99  # garbage at unlabeled steps is neither validated nor used
    torch.testing.assert_close(model(z, tau, d, a, m).pred, model(z, tau, d, b, m).pred)
    torch.testing.assert_close(model(z, tau, d, None).pred, model(z, tau, d, a, torch.zeros_like(m)).pred)


def test_actions_outside_the_space_are_errors_naming_the_value():
    model = tiny()
    z, tau, d, a, m = inputs()
    a[1, 3] = 17
    with pytest.raises(ValueError, match=r"action value 17 outside action space 'crafter'.*\[0, 16\]"):
        model(z, tau, d, a, m)
    km = tiny(action_space="keyboard_mouse")
    z, tau, d, a, m = inputs(space="keyboard_mouse")
    a["keys"][0, 0, 5] = 2
    with pytest.raises(ValueError, match=r"action value 2 .*'keys' \(binary\)"):
        km(z, tau, d, a, m)
    a["keys"][0, 0, 5] = 1
    a["mouse"][0, 0] = -1
    with pytest.raises(ValueError, match=r"action value -1 .*'mouse'"):
        km(z, tau, d, a, m)
    with pytest.raises(ValueError, match="components"):
        km(z, tau, d, {"mouse": a["mouse"]}, m)
    with pytest.raises(ValueError, match="pass a dict"):
        km(z, tau, d, a["mouse"], m)
    with pytest.raises(ValueError, match="integer or bool"):
        model(z, tau, d, a["mouse"].float() * 0, m)


def test_step_action_layouts():
    crafter = get_action_space("crafter")
    assert step_action(crafter, 3, 2).tolist() == [[3], [3]]
    assert step_action(crafter, torch.tensor([1, 2]), 2).shape == (2, 1)
    assert step_action(crafter, None, 2) is None
    km = get_action_space("keyboard_mouse")
    out = step_action(km, {"keys": torch.zeros(23, dtype=torch.long), "mouse": 5}, 2)
    assert out["keys"].shape == (2, 1, 23) and out["mouse"].tolist() == [[5], [5]]


def test_causal_in_time():
    model = tiny()
    z, tau, d, a, m = inputs()
    ref = model(z, tau, d, a, m).pred
    z2, a2 = z.clone(), a.clone()
    z2[:, 3:] += 1.0
    a2[:, 3:] = (a2[:, 3:] + 1) % 17
    out = model(z2, tau, d, a2, m).pred
    torch.testing.assert_close(out[:, :3], ref[:, :3])
    assert not torch.allclose(out[:, 3:], ref[:, 3:])


def test_conditioning_on_tau_d_and_actions():
    model = tiny()
    z, tau, d, a, m = inputs()
    ref = model(z, tau, d, a, m).pred
    assert not torch.allclose(model(z, (tau + 1 / 64).clamp(max=1), d, a, m).pred, ref)
    assert not torch.allclose(model(z, tau, torch.where(d < 1, d * 2, d / 2), a, m).pred, ref)
    assert not torch.allclose(model(z, tau, d, (a + 1) % 17, m).pred, ref)


def test_agent_tokens_are_isolated():
    model = tiny(agent_tokens=2)
    assert model.layout.names[-1] == "agent"
    z, tau, d, a, m = inputs()
    g = torch.Generator().manual_seed(5)
    agent1 = torch.randn(3, 5, 2, 32, generator=g)
    agent2 = torch.randn(3, 5, 2, 32, generator=g)
    out1, out2 = model(z, tau, d, a, m, agent=agent1), model(z, tau, d, a, m, agent=agent2)
    torch.testing.assert_close(out1.pred, out2.pred)  # nothing attends to the agent tokens
    assert out1.agent.shape == (3, 5, 2, 32)
    assert not torch.allclose(out1.agent, out2.agent)
    z2 = z.clone()
    z2[:, 0] += 1.0
    assert not torch.allclose(model(z2, tau, d, a, m, agent=agent1).agent[:, 1:], out1.agent[:, 1:])
    with pytest.raises(ValueError, match="no agent slot"):
        tiny()(z, tau, d, a, m, agent=agent1)


def test_single_images_have_no_temporal_context():
    model = tiny()
    z, tau, d, a, m = inputs(B=3, T=4)
    single = torch.tensor([False, True, False])
    out = model(z, tau, d, a, m, single_image=single).pred
    # A single-image item's frames are independent one-frame sequences without action labels.
    for t in range(4):
        alone = model(z[1:2, t:t + 1], tau[1:2, t:t + 1], d[1:2, t:t + 1], None).pred
        torch.testing.assert_close(out[1, t], alone[0, 0], rtol=1e-5, atol=1e-6)
    z2 = z.clone()
    z2[1, 0] += 1.0
    out2 = model(z2, tau, d, a, m, single_image=single).pred
    torch.testing.assert_close(out2[1, 1:], out[1, 1:], rtol=1e-5, atol=1e-6)
    # Sequence items are untouched by the split.
    seq = model(z[[0, 2]], tau[[0, 2]], d[[0, 2]], a[[0, 2]], m[[0, 2]]).pred
    torch.testing.assert_close(out[[0, 2]], seq, rtol=1e-5, atol=1e-6)
    # Gradients flow through both halves.
    model.train()
    model(z, tau, d, a, m, single_image=single).pred.square().mean().backward()
    assert model.spatial_in.weight.grad.abs().sum() > 0


def test_tau_and_d_off_the_grid_are_errors():
    model = tiny()
    z, tau, d, a, m = inputs()
    with pytest.raises(ValueError, match=r"τ=0.3 is not on the K_max=64 grid"):
        model(z, torch.full_like(tau, 0.3), d, a, m)
    with pytest.raises(ValueError, match=r"d=0.3 is not 1/k"):
        model(z, tau, torch.full_like(d, 0.3), a, m)
    with pytest.raises(ValueError, match=r"d=0.0078125"):  # 1/128 is finer than d_min = 1/64
        model(z, tau, torch.full_like(d, 1 / 128), a, m)


def test_spatial_reshape_is_checked():
    with pytest.raises(ConfigError, match=r"spatial_tokens=5 must divide .* 8·8 = 64"):
        tiny(spatial_tokens=5)
    with pytest.raises(ConfigError, match=r"4·8 = 32 must equal .* 64"):
        tiny(spatial_tokens=4, channels=8)
    model = tiny(spatial_tokens=16)
    assert model.channels == 4
    z, tau, d, a, m = inputs()
    with pytest.raises(ValueError, match="N_b=8"):
        model(z[:, :, :4], tau, d, a, m)


@pytest.mark.parametrize("profile", ["smoke", "small", "gpu"])
def test_profiles_build(profile):
    cfg = load_config(profile)
    model = DynamicsModel.from_config(cfg)
    assert model.spatial_tokens * model.channels == cfg.tokenizer.num_latents * cfg.tokenizer.bottleneck_dim


def test_paper_profile_on_meta_has_the_papers_size():
    cfg = load_config("paper")
    with torch.device("meta"):
        model = DynamicsModel.from_config(cfg)
    n = model.num_params()
    assert 1.5e9 < n < 1.7e9, f"{n / 1e9:.3f}B parameters, the paper's dynamics has 1.6B"
    assert (model.spatial_tokens, model.channels, model.context) == (256, 32, 192)
    assert (cfg.loader.seq_len, cfg.loader.long_seq_len) == (64, 256)


# --------------------------------------------------------------------------- training


def _smoke_cfg(tmp_path, *overrides):
    return load_config("smoke", overrides=["train.steps=4", "train.ckpt_every=2", "train.eval_every=2",
                                           "train.log_every=1", "optim.warmup_steps=1", *overrides])


def _synthetic_batch(cfg, i):
    g = torch.Generator().manual_seed(1000 + i)
    lc = cfg.loader
    T = lc.long_seq_len if lc.long_every and (i + 1) % lc.long_every == 0 else lc.seq_len
    B, nb, db = lc.batch_size, cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim
    return {"z": torch.rand(B, T, nb, db, generator=g) * 2 - 1, "action": torch.randint(0, 17, (B, T), generator=g),
            "action_mask": torch.rand(B, T, generator=g) > 0.2, "single_image": torch.arange(B) == B - 1}


def _holdout(cfg):
    sc = cfg.sampling
    b = _synthetic_batch(cfg, 3)  # a long batch (T2 = 8 ≥ eval_context + eval_frames)
    T = sc.eval_context + sc.eval_frames
    return {k: (v[:, :T] if v.ndim > 1 else torch.zeros_like(v)) for k, v in b.items()}


def test_fit_dynamics_logs_and_resumes_exactly(tmp_path):
    import json
    from dreamer4.train.dynamics import fit_dynamics
    from dreamer4.train.logging import read_metrics
    from dreamer4.train.tokenizer import BatchStream

    cfg = _smoke_cfg(tmp_path)
    full = fit_dynamics(cfg, tmp_path / "full", BatchStream(lambda i: _synthetic_batch(cfg, i)), _holdout(cfg),
                        device=torch.device("cpu"))
    assert full["steps"] == 4 and full["train_step_s"] > 0
    results = json.loads((tmp_path / "full" / "results.json").read_text())
    assert results["kind"] == "dynamics" and "rollout_mse" in results["final"]
    train = read_metrics(tmp_path / "full" / "metrics.jsonl", "train")
    assert [r["seq_len"] for r in train] == [4, 4, 4, 8]  # smoke: every 4th batch is long (T2 = 8)
    assert all(set(r) >= {"loss", "dynamics", "flow", "bootstrap", "step_s"} for r in train)

    crashed = {"done": False}

    def flaky(i):
        if i == 3 and not crashed["done"]:
            crashed["done"] = True
            raise KeyboardInterrupt  # killed after the step-2 checkpoint
        return _synthetic_batch(cfg, i)

    with pytest.raises(KeyboardInterrupt):
        fit_dynamics(cfg, tmp_path / "resumed", BatchStream(flaky), _holdout(cfg), device=torch.device("cpu"))
    fit_dynamics(cfg, tmp_path / "resumed", BatchStream(flaky), _holdout(cfg), device=torch.device("cpu"))
    again = read_metrics(tmp_path / "resumed" / "metrics.jsonl", "train")
    assert [r["step"] for r in again] == [1, 2, 3, 4]
    assert [r["loss"] for r in again] == [r["loss"] for r in train]


def test_step_times_cover_every_batch_length_not_only_the_logged_steps(tmp_path):
    from dreamer4.train.dynamics import fit_dynamics
    from dreamer4.train.tokenizer import BatchStream

    cfg = _smoke_cfg(tmp_path, "train.log_every=4")  # the only logged step, 4, is the long batch
    record = fit_dynamics(cfg, tmp_path / "run", BatchStream(lambda i: _synthetic_batch(cfg, i)), _holdout(cfg),
                          device=torch.device("cpu"))
    assert set(record["train_step_s_by_len"]) == {"4", "8"}


def test_long_batches_must_exceed_the_context(tmp_path):
    from dreamer4.train.dynamics import check_lengths

    with pytest.raises(ConfigError, match="long_seq_len=4 must exceed .*context=4"):
        check_lengths(_smoke_cfg(tmp_path, "loader.long_seq_len=4"))
    check_lengths(_smoke_cfg(tmp_path, "loader.long_seq_len=4", "loader.long_every=0"))


def test_train_dynamics_on_a_latent_cache(tmp_path):
    import numpy as np
    from dreamer4.data.episodes import Episode, write_dataset
    from dreamer4.train.dynamics import latent_file, train_dynamics

    names = ("collect_wood",)
    eps, splits = [], []
    for i in range(4):
        n = 12
        eps.append(Episode(image=np.zeros((n, 8, 8, 3), np.uint8), action=np.arange(n) % 17, reward=np.zeros(n, np.float32),
                           done=np.arange(n) == n - 1, discount=np.ones(n, np.float32), events=np.zeros((n, 1), bool),
                           achievements=np.zeros((n, 1), np.int32), inventory=np.zeros((n, 0), np.int32),
                           event_names=names, inventory_names=(), domain="overworld", seed=i))
        splits.append("holdout" if i == 3 else "train")
    ds = write_dataset(tmp_path / "data", eps, splits, identity={"synthetic": True})
    cfg = _smoke_cfg(tmp_path)
    for info in ds.episodes:
        path = latent_file(tmp_path / "latents", info.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(info.seed)
        np.save(path, rng.uniform(-1, 1, (info.frames, 8, 8)).astype(np.float32))
    record = train_dynamics(cfg, tmp_path / "run", tmp_path / "latents", tmp_path / "data")
    assert record["steps"] == 4 and np.isfinite(record["final"]["holdout_loss"])


def grid_model(spatial_tokens, latent_grid=(4, 4), **kw):
    torch.manual_seed(0)
    return DynamicsModel(latent_tokens=latent_grid[0] * latent_grid[1], latent_dim=2, k_max=64,
                         spatial_tokens=spatial_tokens, registers=0, transformer=TINY, spatial_layout="grid",
                         latent_grid=latent_grid, **kw).eval()


def test_grid_layout_tokens_are_blocks_of_the_latent_grid():
    """spatial_layout=grid: token j holds one block of the latent grid, row-major, and carries its
    block-grid position (2D RoPE in space layers); packed tokens are the flat reshape."""
    z = torch.arange(32.0).reshape(1, 1, 16, 2)  # a 4×4 latent grid, 2 values per latent
    model = grid_model(4)
    assert model.blocks == (2, 2) and model.layout.groups[-1].grid == (2, 2)
    tokens = model.to_tokens(z)
    assert torch.equal(tokens[0, 0, 1], z[0, 0, [2, 3, 6, 7]].reshape(-1))  # rows 0–1, columns 2–3
    assert torch.equal(model.from_tokens(tokens), z)
    assert grid_model(8).blocks == (1, 2) and grid_model(16).blocks == (1, 1)
    packed = DynamicsModel(latent_tokens=16, latent_dim=2, k_max=64, spatial_tokens=4, registers=0, transformer=TINY)
    assert torch.equal(packed.to_tokens(z)[0, 0, 1], z[0, 0, 4:8].reshape(-1))
    assert packed.layout.groups[-1].grid is None


def test_grid_tokens_know_their_place_without_learned_positions():
    """With the learned slot embedding zeroed, packed tokens carry no position, so the model is
    equivariant to permuting them; grid tokens carry their block's 2D RoPE position, so it is not."""
    g = torch.Generator().manual_seed(0)
    z = torch.rand(1, 1, 16, 2, generator=g) * 2 - 1
    tau, d, a = torch.zeros(1, 1), torch.ones(1, 1), torch.zeros(1, 1, dtype=torch.long)
    perm = torch.randperm(16, generator=g)
    for layout, equivariant in (("packed", True), ("grid", False)):
        model = grid_model(16) if layout == "grid" else DynamicsModel(
            latent_tokens=16, latent_dim=2, k_max=64, spatial_tokens=16, registers=0, transformer=TINY).eval()
        with torch.no_grad():
            model.spatial_pos.zero_()
            model.spatial_out.weight.normal_(0, 0.2)
        ref = model(z, tau, d, a).pred
        out = model(z[:, :, perm], tau, d, a).pred
        assert torch.allclose(out, ref[:, :, perm], atol=1e-5) == equivariant, layout


def test_grid_layout_needs_latents_on_a_grid():
    with pytest.raises(ConfigError, match="spatial_layout='grid' needs latents on the patch grid"):
        DynamicsModel(latent_tokens=16, latent_dim=2, k_max=64, spatial_tokens=4, transformer=TINY,
                      spatial_layout="grid", latent_grid=None)
    with pytest.raises(ConfigError, match="spatial_tokens=32 must divide the tokenizer's 16 latents"):
        grid_model(32, channels=1)  # half a latent per token
    cfg = load_config("small", overrides=["dynamics.spatial_layout=grid", "dynamics.spatial_tokens=25"])
    assert DynamicsModel.from_config(cfg).blocks == (2, 2)  # the small tokenizer's 10×10 patch grid


def test_spatial_layout_leaves_older_hashes_alone():
    from dreamer4.records import config_hash

    base = load_config("small")
    assert config_hash(base) == config_hash(load_config("small", overrides=["dynamics.spatial_layout=packed"]))
    assert config_hash(base) != config_hash(load_config("small", overrides=["dynamics.spatial_layout=grid"]))


def _lstsq_gains(t, p, m2, m11):
    """The skip's gains by a direct 2×2 least-squares solve (one channel)."""
    if p is None:
        return t * m2 / (t * t * m2 + (1 - t) ** 2), 0.0
    sigma = torch.tensor([[t * t * m2 + (1 - t) ** 2, t * p * m11], [t * p * m11, p * p * m2 + (1 - p) ** 2]],
                         dtype=torch.float64)
    return torch.linalg.solve(sigma, torch.tensor([t * m2, p * m11], dtype=torch.float64)).tolist()


def test_context_skip_is_the_least_squares_estimate_from_both_frames():
    model = tiny(context_skip=True)
    g = torch.Generator().manual_seed(1)
    clean = torch.rand(4, 6, NB, DB, generator=g) * 2 - 1
    model.init_context_skip(clean)
    c = clean.double()
    torch.testing.assert_close(model.skip_m2.double(), c.square().mean((0, 1, 2)))
    torch.testing.assert_close(model.skip_m11.double(), (c[:, 1:] * c[:, :-1]).mean((0, 1, 2)))
    z, tau, d, a, m = inputs(B=3, T=4)
    with torch.no_grad():
        model.spatial_out.weight.zero_()  # network part = 0: the prediction is the skip alone
    pred = model(z, tau, d, a, m).pred.double()
    m2, m11 = model.skip_m2.tolist(), model.skip_m11.tolist()
    for b, t, ch in ((0, 0, 0), (1, 2, 3), (2, 3, 7), (0, 1, 5)):
        wc, wp = _lstsq_gains(float(tau[b, t]), float(tau[b, t - 1]) if t else None, m2[ch], m11[ch])
        want = wc * z[b, t, :, ch].double() + (wp * z[b, t - 1, :, ch].double() if t else 0.0)
        torch.testing.assert_close(pred[b, t, :, ch], want, rtol=1e-4, atol=1e-5)
    # single images: their own frame only
    single = torch.tensor([False, True, False])
    out = model(z, tau, d, a, m, single_image=single).pred.double()
    wc, _ = _lstsq_gains(float(tau[1, 2]), None, m2[0], m11[0])
    torch.testing.assert_close(out[1, 2, :, 0], wc * z[1, 2, :, 0].double(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out[[0, 2]], pred[[0, 2]])
    # clean input → itself; pure noise after a clean frame → the previous frame times m11/m2
    ones = torch.ones(1, 2)
    torch.testing.assert_close(model(z[:1, :2], ones, d[:1, :2], a[:1, :2]).pred, z[:1, :2])
    tau2 = torch.tensor([[1.0, 0.0]])
    got = model(z[:1, :2], tau2, d[:1, :2], a[:1, :2]).pred[0, 1]
    torch.testing.assert_close(got, (model.skip_m11 / model.skip_m2).float() * z[0, 0], rtol=1e-4, atol=1e-5)


def test_context_skip_needs_x_prediction_and_leaves_older_hashes_alone():
    from dreamer4.records import config_hash

    with pytest.raises(ConfigError, match="needs objective.prediction='x', got 'v'"):
        DynamicsModel.from_config(load_config("small", overrides=["dynamics.context_skip=true",
                                                                  "objective.prediction=v"]))
    base = load_config("small")
    assert config_hash(base) == config_hash(load_config("small", overrides=["dynamics.context_skip=false"]))
    assert config_hash(base) != config_hash(load_config("small", overrides=["dynamics.context_skip=true"]))


@pytest.mark.skipif(not (shutil.which("g++") or shutil.which("c++")), reason="inductor needs a C++ compiler")
def test_compiled_training_forward_equals_eager_and_keeps_the_state_dict():
    model = tiny().train()
    keys = list(model.state_dict())
    z, tau, d, a, m = inputs(B=4, T=4)
    single = torch.tensor([False, True, False, True])
    eager = model(z, tau, d, a, m, single).pred
    model.compile_for_training()
    calls = []
    compiled = model.__dict__["_compiled_transformer"]
    model.__dict__["_compiled_transformer"] = lambda *args: calls.append(1) or compiled(*args)
    torch.testing.assert_close(model(z, tau, d, a, m, single).pred, eager, rtol=1e-4, atol=1e-5)
    assert len(calls) == 2  # the sequences and the single images
    assert list(model.state_dict()) == keys
    model.eval()  # evaluation and streaming stay eager
    with torch.no_grad():
        model(z, tau, d, a, m)
        model(z[:, :1], tau[:, :1], d[:, :1], a[:, :1], m[:, :1], cache=model.init_cache(4), write=True)
    assert len(calls) == 2
