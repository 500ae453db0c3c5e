"""Agent tokens and heads: isolation, MTP alignment, distributions, loading, rollouts, acting."""

import numpy as np
import pytest
import torch

from dreamer4.actions import get_action_space
from dreamer4.agent.heads import AgentModel, PolicyHead, TaskEmbedding
from dreamer4.agent.imagination import imagination_loss, rollout
from dreamer4.agent.policy import PixelPolicy, observation_signal
from dreamer4.config_load import load_config
from dreamer4.dynamics import DynamicsModel
from dreamer4.envs.tasks import AGENT_TASKS
from dreamer4.tokenizer import Tokenizer
from dreamer4.train.agent import _mtp_action, agent_forward, agent_terms, freeze_for_imagination
from dreamer4.train.checkpoint import save_checkpoint


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models on shared cores: one intra-op thread avoids spin-wait contention (10-30× faster)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def smoke_cfg(*overrides):
    return load_config("smoke", overrides=["train.precision=fp32", *overrides])


def model_for(cfg, seed=0):
    torch.manual_seed(seed)
    model = AgentModel.from_config(cfg).eval()
    with torch.no_grad():  # non-trivial weights everywhere (some output layers start at zero)
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    return model


def batch_inputs(cfg, B=3, T=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(B, T, cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim, generator=g) * 2 - 1
    tau = torch.randint(0, 64, (B, T), generator=g) / 64
    d = 1 / 2 ** torch.randint(0, 7, (B, T), generator=g).float()
    a = torch.randint(0, 17, (B, T), generator=g)
    return z, tau, d, a, torch.ones(B, T, dtype=torch.bool)


# --------------------------------------------------------------------------- isolation


def test_world_model_predictions_do_not_depend_on_the_task():
    cfg = smoke_cfg("agent.tokens=2")
    model = model_for(cfg)
    z, tau, d, a, m = batch_inputs(cfg)
    out1, h1 = model(z, tau, d, torch.tensor([0, 1, 2]), a, m)
    out2, h2 = model(z, tau, d, torch.tensor([5, 9, 21]), a, m)
    assert torch.equal(out1.pred, out2.pred)  # bit-identical: nothing attends to agent tokens
    assert h1.shape == (3, 5, 2 * cfg.dynamics.transformer.width)
    assert not torch.allclose(h1, h2)  # ... while the agent itself reads its task
    # with a KV cache too: stream frame by frame under two tasks
    preds = []
    for task in (torch.tensor([0, 1, 2]), torch.tensor([3, 4, 5])):
        cache = model.dynamics.init_cache(3)
        with torch.no_grad():
            preds.append(torch.cat([model(z[:, t:t + 1], tau[:, t:t + 1], d[:, t:t + 1], task, a[:, t:t + 1],
                                          m[:, t:t + 1], cache=cache, write=True)[0].pred for t in range(5)], 1))
    assert torch.equal(preds[0], preds[1])


def test_no_task_variant_ignores_the_task():
    emb = TaskEmbedding(len(AGENT_TASKS), 2, 8, task_input="none")
    out = emb(torch.arange(len(AGENT_TASKS)))
    assert out.shape == (len(AGENT_TASKS), 2, 8)
    assert torch.equal(out, out[:1].expand_as(out))
    onehot = TaskEmbedding(len(AGENT_TASKS), 2, 8)
    assert not torch.allclose(onehot(torch.tensor([0])), onehot(torch.tensor([1])))
    with pytest.raises(ValueError, match="task id"):
        onehot(torch.tensor([len(AGENT_TASKS)]))


# --------------------------------------------------------------------------- MTP alignment


def test_heads_targets_are_action_and_reward_at_t_plus_n():
    cfg = smoke_cfg("agent.mtp=3")
    model = model_for(cfg)
    B, T = 2, 7
    action = (torch.arange(T) * 3 + 1)[None].repeat(B, 1) % 17
    valid = torch.ones(B, T, dtype=torch.bool)
    tgt, mask = _mtp_action(model.space, action, model.heads.policy.distances, valid)
    assert model.heads.policy.distances == (1, 2, 3) and model.heads.reward.distances == (0, 1, 2)
    for t in range(T):
        for l, n in enumerate((1, 2, 3)):
            assert bool(mask[0, t, l]) == (t + n < T)
            if t + n < T:
                assert int(tgt[0, t, l]) == int(action[0, t + n])


def test_trained_mtp_heads_predict_step_t_plus_n():
    """Features that say only 'this is step t' (one-hot t): the distance-n output layer can only fit
    the action at t + n if the targets are aligned that way."""
    cfg = smoke_cfg("agent.mtp=3", "agent.head_hidden=64", "agent.reward_items=all")  # one relevant item trains both
    torch.manual_seed(0)
    model = AgentModel.from_config(cfg)
    T, F = 9, model.heads.policy.trunk[0].weight.shape[0]
    h = torch.zeros(1, T, F)
    h[0, torch.arange(T), torch.arange(T)] = 3.0
    action = ((torch.arange(T) * 5 + 2) % 17)[None]
    reward = (torch.arange(T) % 3 == 0).float()[None]
    batch = {"relevant": torch.tensor([True]), "action": action, "action_mask": torch.ones(1, T, dtype=torch.bool),
             "task_reward": reward, "single_image": torch.tensor([False])}
    opt = torch.optim.Adam(model.heads.parameters(), lr=2e-2)
    for _ in range(120):
        terms, _ = agent_terms(model, h, batch, cfg)
        opt.zero_grad()
        (terms["bc"] + terms["reward"]).backward()
        opt.step()
    with torch.no_grad():
        pred = model.heads.policy(h)[0].argmax(-1)  # (T, L)
        rew = model.heads.reward(h)[0]  # (T, L, K)
        from dreamer4.agent.losses import twohot_decode
        rew = twohot_decode(rew, model.heads.bins)
    for t in range(T):
        for l, n in enumerate((1, 2, 3)):
            if t + n < T:
                assert int(pred[t, l]) == int(action[0, t + n])
        for l, n in enumerate((0, 1, 2)):
            if t + n < T:
                assert abs(float(rew[t, l]) - float(reward[0, t + n])) < 0.15


def test_reward_target_adds_the_health_term_only_when_set():
    from dreamer4.errors import ConfigError
    from dreamer4.train.agent import reward_target

    batch = {"task_reward": torch.tensor([[0.0, 1.0, 0.0]]), "health_change": torch.tensor([[0.0, -2.0, 1.0]])}
    assert reward_target(batch, smoke_cfg()).tolist() == [[0.0, 1.0, 0.0]]  # the paper's sparse task reward
    assert reward_target(batch, smoke_cfg("agent.health_reward=0.1"))[0].tolist() == pytest.approx([0.0, 0.8, 0.1])
    assert reward_target({"task_reward": batch["task_reward"]}, smoke_cfg()).shape == (1, 3)  # no health needed
    with pytest.raises(ConfigError, match="agent.health_reward=-0.1 must be ≥ 0"):
        smoke_cfg("agent.health_reward=-0.1")


def test_phase2_masks_bc_on_relevant_dynamics_on_uniform():
    cfg = smoke_cfg()
    model = model_for(cfg)
    z, _, _, a, m = batch_inputs(cfg, B=2, T=4)
    base = {"z": z, "action": a, "action_mask": m, "task": torch.tensor([0, 1]),
            "task_reward": torch.ones(2, 4), "single_image": torch.zeros(2, dtype=torch.bool)}
    terms, metrics = agent_forward(model, dict(base, relevant=torch.zeros(2, dtype=torch.bool)), cfg, torch.device("cpu"))
    terms = {k: v.detach() for k, v in terms.items()}
    assert float(terms["bc"]) == 0.0 and float(metrics["bc_items"]) == 0 and float(terms["dynamics"]) > 0
    terms, metrics = agent_forward(model, dict(base, relevant=torch.ones(2, dtype=torch.bool)), cfg, torch.device("cpu"))
    terms = {k: v.detach() for k, v in terms.items()}
    assert float(terms["dynamics"]) == 0.0 and float(terms["bc"]) > 0 and float(metrics["bc_items"]) == 2
    scratch = smoke_cfg("agent.world_model=false")
    terms, _ = agent_forward(model, dict(base, relevant=torch.ones(2, dtype=torch.bool)), scratch, torch.device("cpu"))
    assert set(terms) == {"bc", "reward"}


def test_phase2_terms_for_keyboard_mouse_actions():
    """The VPT action space: 23 binary keys + a 121-way mouse, as the loader's dict batches hold them."""
    cfg = smoke_cfg("dynamics.action_space=keyboard_mouse", "vpt.height=64", "vpt.width=64")
    model = model_for(cfg)
    assert model.heads.task.num_tasks == 20  # the paper's tasks, the ids of a VPT import
    B, T = 2, 4
    g = torch.Generator().manual_seed(0)
    batch = {"z": torch.rand(B, T, 8, 8, generator=g) * 2 - 1,
             "action": {"keys": torch.rand(B, T, 23, generator=g) < 0.2, "mouse": torch.randint(0, 121, (B, T), generator=g)},
             "action_mask": torch.ones(B, T, dtype=torch.bool), "task": torch.tensor([0, 19]),
             "task_reward": torch.zeros(B, T), "relevant": torch.tensor([True, False]),
             "single_image": torch.zeros(B, dtype=torch.bool)}
    terms, _ = agent_forward(model, batch, cfg, torch.device("cpu"))
    assert set(terms) == {"dynamics", "bc", "reward"} and all(torch.isfinite(v) for v in terms.values())
    sum(terms.values()).backward()
    assert model.heads.policy.out[0].weight.grad is not None


# --------------------------------------------------------------------------- distributions


@pytest.mark.parametrize("space", ["crafter", "keyboard_mouse"])
def test_policy_distribution_math(space):
    torch.manual_seed(0)
    head = PolicyHead(get_action_space(space), 16, 32, 1, (1, 2))
    h = torch.randn(4, 3, 16)
    logits = head(h)
    O = 17 if space == "crafter" else 23 + 121
    assert logits.shape == (4, 3, 2, O)
    g = torch.Generator().manual_seed(0)
    a = head.sample(logits, generator=g)
    lp = head.log_prob(logits, a)
    assert lp.shape == (4, 3, 2) and bool((lp <= 0).all())
    assert torch.allclose(head.kl(logits, logits), torch.zeros(4, 3, 2), atol=1e-6)
    assert bool((head.kl(logits, logits.flip(0)) >= -1e-6).all())
    if space == "keyboard_mouse":
        assert set(a) == {"keys", "mouse"} and a["keys"].shape == (4, 3, 2, 23)
        assert int(a["mouse"].max()) < 121 and set(a["keys"].unique().tolist()) <= {0, 1}
    else:
        assert int(a.max()) < 17
        # sampling follows the softmax: empirical frequencies over many draws
        many = head.sample(logits[:1, :1, :1].expand(20000, 1, 1, O), generator=g)
        freq = torch.bincount(many.flatten(), minlength=17).float() / 20000
        assert torch.allclose(freq, torch.softmax(logits[0, 0, 0], -1), atol=0.02)


def test_reward_and_value_heads_start_at_zero():
    cfg = smoke_cfg()
    torch.manual_seed(0)
    model = AgentModel.from_config(cfg)
    h = torch.randn(2, 3, model.heads.policy.trunk[0].weight.shape[0])
    assert torch.allclose(model.heads.reward_now(h), torch.zeros(2, 3), atol=1e-6)


# --------------------------------------------------------------------------- loading, imagination, acting


def test_world_model_checkpoint_loads_into_the_agent(tmp_path):
    cfg = smoke_cfg()
    torch.manual_seed(1)
    dyn = DynamicsModel.from_config(cfg)  # pretrained without an agent slot
    save_checkpoint(tmp_path / "dyn.pt", step=0, model=dyn)
    agent = AgentModel.from_config(cfg)
    agent.load_world_model(tmp_path / "dyn.pt")
    assert torch.equal(agent.dynamics.spatial_in.weight, dyn.spatial_in.weight)
    z, tau, d, a, m = batch_inputs(cfg)
    with torch.no_grad():  # same predictions as the pretrained model: the agent slot changes nothing
        torch.testing.assert_close(agent(z, tau, d, torch.zeros(3, dtype=torch.long), a, m)[0].pred,
                                   dyn(z, tau, d, a, m).pred, rtol=1e-5, atol=1e-6)
    other = smoke_cfg("dynamics.spatial_tokens=2")
    with pytest.raises(ValueError, match="not a dynamics checkpoint"):
        AgentModel.from_config(other).load_world_model(tmp_path / "dyn.pt")


def test_rollout_and_imagination_update_touch_only_policy_and_value():
    cfg = smoke_cfg()
    model = model_for(cfg)
    freeze_for_imagination(model)
    import copy
    prior = copy.deepcopy(model.heads.policy).requires_grad_(False)
    z = torch.rand(2, 2, cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim) * 2 - 1
    task = torch.tensor([0, 4])
    runs = [rollout(model, cfg.objective, cfg.sampling, z, task, 3, generator=torch.Generator().manual_seed(7))
            for _ in range(2)]
    assert runs[0]["features"].shape == (2, 4, cfg.dynamics.transformer.width)
    assert runs[0]["action"].shape == (2, 3) and runs[0]["z"].shape == (2, 3, 8, 8)
    assert torch.equal(runs[0]["features"], runs[1]["features"]) and torch.equal(runs[0]["action"], runs[1]["action"])
    loss = imagination_loss(model, prior, runs[0]["features"], runs[0]["action"], cfg.agent)
    assert set(loss.terms) == {"policy", "value"}
    sum(loss.terms.values()).backward()
    grads = {n for n, p in model.named_parameters() if p.grad is not None}
    assert grads and all(n.startswith(("heads.policy.", "heads.value.")) for n in grads)
    assert any(n.startswith("heads.value.") for n in grads) and any(n.startswith("heads.policy.") for n in grads)
    assert all(p.grad is None for p in prior.parameters())


def test_pixel_policy_streaming_equals_the_full_pass():
    """Acting with both KV caches gives the agent features of one full pass over the episode."""
    cfg = smoke_cfg("agent.world_model=false")  # clean inputs (τ = 1): no corruption noise
    assert observation_signal(cfg) == 1.0
    torch.manual_seed(0)
    tok = Tokenizer(cfg.tokenizer).eval()
    agent = model_for(cfg)
    N, T = 2, 6  # T > both contexts (4): the sliding windows are exercised
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (N, T, 64, 64, 3), dtype=np.uint8)
    task = np.array([3, 7])
    policy = PixelPolicy(tok, agent, signal=1.0, seed=0)
    policy.reset(N)
    feats, actions = [], []
    for t in range(T):
        feats.append(policy.features(frames[:, t], task))
        policy.prev = torch.as_tensor(rng.integers(0, 17, N))  # the action that leads to frame t + 1
        actions.append(policy.prev)
    with torch.no_grad():
        z = tok.encode(torch.as_tensor(frames))
        a = torch.stack([torch.zeros(N, dtype=torch.long)] + actions[:-1], 1)
        mask = torch.ones(N, T, dtype=torch.bool)
        mask[:, 0] = False
        _, h = agent(z, torch.ones(N, T), torch.full((N, T), 1 / 64), torch.as_tensor(task), a, mask)
    torch.testing.assert_close(torch.stack(feats, 1), h, rtol=1e-4, atol=1e-4)


def test_pixel_policy_is_deterministic_per_seed():
    cfg = smoke_cfg()
    torch.manual_seed(0)
    tok = Tokenizer(cfg.tokenizer).eval()
    agent = model_for(cfg)
    frames = np.random.default_rng(1).integers(0, 256, (5, 3, 64, 64, 3), dtype=np.uint8)
    outs = []
    for seed in (0, 0, 1):
        policy = PixelPolicy.from_config(cfg, tok, agent, seed=seed)
        policy.reset(3)
        outs.append(np.stack([policy.act(frames[t], np.array([0, 1, 2])) for t in range(5)]))
    assert np.array_equal(outs[0], outs[1]) and outs[0].shape == (5, 3)
    assert outs[0].min() >= 0 and outs[0].max() < 17


# --------------------------------------------------------------------------- continuation, mixture routing


def test_trained_continuation_head_predicts_the_terminal_frame_itself():
    """Features that say only 'this is step t': the head can fit any function of t, so after training
    it predicts termination exactly where the targets put it — at the terminal frame (distance 0),
    not the frame before or after it."""
    cfg = smoke_cfg("agent.continuation=true", "agent.head_hidden=64")
    torch.manual_seed(0)
    model = AgentModel.from_config(cfg)
    T, F = 9, model.heads.policy.trunk[0].weight.shape[0]
    h = torch.zeros(2, T, F)
    h[:, torch.arange(T), torch.arange(T)] = 3.0
    terminal = torch.zeros(2, T, dtype=torch.bool)
    terminal[0, 5] = True  # item 0 dies on entering frame 5 (its last frame would be 5; the rest is padding)
    terminal[1, 5] = True
    batch = {"relevant": torch.tensor([True, False]), "action": torch.zeros(2, T, dtype=torch.long),
             "action_mask": torch.ones(2, T, dtype=torch.bool), "task_reward": torch.zeros(2, T),
             "single_image": torch.tensor([False, False]), "terminal": terminal,
             "coverage": torch.full((2, T), T)}  # every frame in T windows: both weightings agree
    opt = torch.optim.Adam(model.heads.continuation.parameters(), lr=5e-2)
    for _ in range(150):
        terms, metrics = agent_terms(model, h, batch, cfg)
        opt.zero_grad()
        terms["continuation"].backward()
        opt.step()
    assert float(metrics["terminal_frames"]) == 2
    with torch.no_grad():
        p_end = 1 - model.heads.continue_prob(h[0])
    assert float(p_end[5]) > 0.9
    assert all(float(p_end[t]) < 0.1 for t in range(T) if t != 5), p_end


@pytest.mark.parametrize("weighting", ["window", "step"])
def test_continuation_term_weights_frames_by_their_window_coverage_under_step(weighting):
    from dreamer4.agent import losses as L

    cfg = smoke_cfg("agent.continuation=true", f"agent.continuation_weight={weighting}")
    torch.manual_seed(0)
    model = AgentModel.from_config(cfg)
    T, F = 4, model.heads.policy.trunk[0].weight.shape[0]
    h = torch.randn(2, T, F)
    terminal = torch.zeros(2, T, dtype=torch.bool)
    terminal[1, 3] = True
    coverage = torch.tensor([[2, 3, 4, 4], [4, 3, 2, 1]])  # item 1's window ends at its episode's death
    batch = {"relevant": torch.tensor([True, False]), "action": torch.zeros(2, T, dtype=torch.long),
             "action_mask": torch.ones(2, T, dtype=torch.bool), "task_reward": torch.zeros(2, T),
             "single_image": torch.tensor([False, False]), "terminal": terminal, "coverage": coverage}
    terms, _ = agent_terms(model, h, batch, cfg)
    weight = T / coverage.float() if weighting == "step" else None
    want = L.continuation_nll(model.heads.continuation(h), terminal, torch.ones(2, T, dtype=torch.bool), weight)
    torch.testing.assert_close(terms["continuation"], want)


def test_continuation_head_is_off_by_default_and_starts_near_always_continue():
    assert AgentModel.from_config(smoke_cfg()).heads.continuation is None
    model = AgentModel.from_config(smoke_cfg("agent.continuation=true"))
    h = torch.randn(3, model.heads.policy.trunk[0].weight.shape[0])
    torch.testing.assert_close(model.heads.continue_prob(h), torch.full((3,), float(torch.sigmoid(torch.tensor(5.0)))))
    assert torch.equal(AgentModel.from_config(smoke_cfg()).heads.continue_prob(h), torch.ones(3))


def _routing_batch(cfg, seed=0):
    """Five items: relevant, uniform, uniform single image, and two of the extra source."""
    g = torch.Generator().manual_seed(seed)
    B, T = 5, 4
    return {"z": torch.rand(B, T, cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim, generator=g) * 2 - 1,
            "action": torch.randint(0, 17, (B, T), generator=g), "action_mask": torch.ones(B, T, dtype=torch.bool),
            "task": torch.tensor([0, 1, 2, 3, 4]), "task_reward": (torch.rand(B, T, generator=g) < 0.3).float(),
            "terminal": torch.rand(B, T, generator=g) < 0.2,
            "relevant": torch.tensor([True, False, False, False, False]),
            "single_image": torch.tensor([False, False, True, False, False]),
            "extra": torch.tensor([False, False, False, True, True]),
            "coverage": torch.randint(1, T + 1, (B, T), generator=g),  # windows covering each frame (≤ T)
            "mixture_weight": torch.tensor([0.2, 2.0, 0.0, 1.0, 1.0])}  # p_uniform / p_mixture (0: never drawn)


@pytest.mark.parametrize("reward_items", ["all", "relevant", "uniform", "weighted"])
def test_mixture_routing_which_items_each_loss_sees(reward_items):
    """Paper §4.1 "Data mixture": BC on the relevant half, dynamics on the uniform half, reward on the
    mixture (`all`; `relevant` and `uniform` the A/Bs); the extra source feeds only the continuation head. Checked
    twice: the item masks, and that changing an item's targets moves exactly the terms that see it."""
    from dreamer4.train.agent import loss_items

    cfg = smoke_cfg("agent.continuation=true", "agent.extra_source=random", f"agent.reward_items={reward_items}")
    batch = _routing_batch(cfg)
    items = {k: v.tolist() for k, v in loss_items(batch, cfg).items()}
    assert items["bc"] == [True, False, False, False, False]
    assert items["dynamics"] == [False, True, True, False, False]
    assert items["reward"] == {"all": [True, True, False, False, False], "relevant": [True, False, False, False, False],
                               "uniform": [False, True, False, False, False],
                               "weighted": [True, True, False, False, False]}[reward_items]
    assert items["continuation"] == [True, True, False, True, True]

    model = model_for(cfg)
    dev = torch.device("cpu")

    def terms(b):
        with torch.no_grad():
            return {k: float(v) for k, v in agent_forward(model, b, cfg, dev, torch.Generator().manual_seed(3))[0].items()}

    base = terms(batch)
    assert set(base) == {"dynamics", "bc", "reward", "continuation"}
    for i in range(5):
        moved = {}
        b = dict(batch, action=batch["action"].clone(), task_reward=batch["task_reward"].clone(),
                 terminal=batch["terminal"].clone(), z=batch["z"].clone())
        b["action"][i] = (b["action"][i] + 1) % 17
        b["task_reward"][i] = 1 - b["task_reward"][i]
        b["terminal"][i] = ~b["terminal"][i]
        b["z"][i] = -b["z"][i]  # changes the dynamics targets, and h of item i only (items are independent)
        got = terms(b)
        for k in ("bc", "reward", "continuation", "dynamics"):
            moved[k] = abs(got[k] - base[k]) > 1e-6
        assert moved == {k: items[k][i] for k in moved}, (i, moved)


def test_holdout_reward_nll_scores_every_event_window_whatever_the_training_items():
    """The holdout batch is all event windows; `reward_items: uniform` trains on none of them, but the holdout
    reward NLL must still score them (it was 0 — no items — for such runs in sitting 12's Phase 2 records)."""
    from dreamer4.train.agent import evaluate_agent

    cfg = smoke_cfg("agent.reward_items=uniform")
    b = _routing_batch(cfg)
    holdout = dict(b, relevant=torch.ones(5, dtype=torch.bool), extra=torch.zeros(5, dtype=torch.bool),
                   single_image=torch.zeros(5, dtype=torch.bool))
    got = evaluate_agent(model_for(cfg), holdout, cfg, torch.device("cpu"))
    assert got["holdout_reward_items"] == 5 and got["holdout_reward"] > 0


def test_calibration_reports_the_raw_head_outputs():
    """Heads with known outputs (reward head at its zero init, a constant continuation probability):
    the report gives exactly those, teacher-forced and along imagined rollouts, against the recorded
    counts of the same windows (frames after the context for the imagined reading)."""
    from dreamer4.agent.calibration import calibrate

    cfg = smoke_cfg("agent.continuation=true")
    torch.manual_seed(0)
    model = AgentModel.from_config(cfg).eval()
    with torch.no_grad():
        model.heads.continuation.out.bias.fill_(2.0)  # weight is zero-initialised: p = σ(2) everywhere
    N, Tc, H = 3, cfg.imagine.context, cfg.imagine.horizon
    T = Tc + H
    z, _, _, a, m = batch_inputs(cfg, B=N, T=T)
    reward = torch.zeros(N, T)
    reward[0, 1], reward[1, Tc + 1] = 1.0, 1.0
    terminal = torch.zeros(N, T, dtype=torch.bool)
    terminal[2, T - 1] = True
    batch = {"z": z, "action": a, "action_mask": m, "task": torch.tensor([0, 1, 2]), "task_reward": reward,
             "terminal": terminal}
    out = calibrate(model, cfg, batch, seed=0, imagine=True)
    end = 1 - float(torch.sigmoid(torch.tensor(2.0)))
    tf, im = out["teacher_forced"], out["imagined"]
    assert tf["reward"]["predicted"] == pytest.approx(0.0, abs=1e-6) and tf["termination"]["predicted"] == pytest.approx(end, abs=1e-6)
    assert (tf["reward"]["events"], tf["reward"]["steps"], tf["termination"]["events"]) == (2, N * T, 1)
    assert (im["reward"]["events"], im["reward"]["steps"], im["termination"]["events"]) == (1, N * H, 1)
    assert im["termination"]["predicted"] == pytest.approx(end, abs=1e-6)
    assert tf["termination"]["ratio"] == pytest.approx(end / (1 / (N * T)))
    none = calibrate(AgentModel.from_config(smoke_cfg()).eval(), smoke_cfg(), batch, imagine=False)
    assert none["teacher_forced"]["termination"]["predicted"] == 0.0 and "imagined" not in none


def test_imagination_stops_returns_at_a_predicted_end():
    """A continuation head that predicts an end at the first imagined frame: the return of s_0 is the
    reward of entering s_1 alone (no bootstrap), and only s_0 enters the policy and value losses."""
    import copy

    from dreamer4.agent import losses as L

    cfg = smoke_cfg("agent.continuation=true")
    model = model_for(cfg)
    freeze_for_imagination(model)
    prior = copy.deepcopy(model.heads.policy).requires_grad_(False)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(4, 4, model.heads.policy.trunk[0].weight.shape[0], generator=g)
    actions = torch.randint(0, 17, (4, 3), generator=g)
    with torch.no_grad():
        model.heads.continuation.out.weight.zero_()
        model.heads.continuation.out.bias.fill_(-5.0)  # P(continue) ≈ 0.007 everywhere: s_1 is an end
    loss = imagination_loss(model, prior, feats, actions, cfg.agent)
    reward = model.heads.reward_now(feats)
    assert float(loss.metrics["ended"]) == 1.0
    torch.testing.assert_close(loss.metrics["return"], reward[:, 1].mean())  # R_0 = r_1, masked mean over s_0
    # the same loss from s_0 alone: the states after the end contribute nothing
    alone = imagination_loss(model, prior, feats[:, :2], actions[:, :1], cfg.agent)
    for k in ("policy", "value"):
        torch.testing.assert_close(loss.terms[k], alone.terms[k])
    with torch.no_grad():  # and without the head, c_t ≡ 1: the returns look past s_1
        model.heads.continuation = None
    assert not torch.allclose(imagination_loss(model, prior, feats, actions, cfg.agent).metrics["return"],
                              reward[:, 1].mean())


def test_extra_source_sampler_takes_the_agent_end_share_and_keeps_its_own_stream():
    """`agent.extra_end_frac` reaches the extra source's loader (only it): its windows' share that ends an
    episode; the main loader's sampling is untouched."""
    from dreamer4.train.agent import extra_loader_config

    cfg = smoke_cfg("agent.continuation=true", "agent.extra_source=random", "agent.extra_end_frac=0.5")
    extra = extra_loader_config(cfg, cfg.loader)
    assert extra.end_frac == 0.5 and cfg.loader.end_frac == 0.0
    assert (extra.batch_size, extra.relevant_frac, extra.single_image_frac) == (cfg.agent.extra_items, 0.0, 0.0)
    assert extra.seed == cfg.loader.seed + 1
