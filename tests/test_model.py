"""Tests of the model in foretac.py and its configuration in config.py, on CPU with the tiny smoke config.

Run: python -m pytest -q tests/test_model.py

Every random draw is seeded: data through local `torch.Generator`s, module initialization (which
reads torch's global generator) inside `seeded(...)`, which restores the global state afterwards.
"""
from __future__ import annotations

import ast
import copy
import math
import re
import sys
from pathlib import Path

import pytest
import torch

import act
import config
import foretac
from common import VARIANTS, UserError
from config import Config, ModelConfig, load_config

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"
FORECAST_VARIANTS = ["foretac", "cross_forecast"]


def seeded(seed: int, build):
    """`build()` with torch's global generator seeded to `seed` (module init draws from it), state restored."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_cfg(variant: str = "foretac", *overrides: str) -> Config:
    return load_config(SMOKE, [f"model.variant={variant}", *overrides])


def make_model(variant: str = "foretac", *overrides: str, seed: int = 0) -> foretac.PolicyModule:
    return seeded(seed, lambda: foretac.build_model(make_cfg(variant, *overrides)))


def make_batch(cfg: ModelConfig, B: int = 3, seed: int = 0) -> dict:
    g = gen(seed)
    s = cfg.image_size
    return {
        "images": torch.randint(0, 256, (B, cfg.n_cams, 3, s, s), dtype=torch.uint8, generator=g),
        "instruction": ["insert the peg into the hole", "wipe the board", "unscrew the cap"][:B] + ["lift the chip"] * max(0, B - 3),
        "state": torch.rand(B, cfg.state_dim, generator=g) * 2 - 1,
        "tactile": torch.rand(B, cfg.tactile_history, 2, 7, 4, generator=g),
        "actions": torch.randn(B, cfg.horizon, cfg.action_dim, generator=g),
        "actions_mask": torch.ones(B, cfg.horizon, dtype=torch.bool),
        "tactile_future": torch.rand(B, len(cfg.forecast_offsets), 2, 7, 4, generator=g),
    }


def sample(model: foretac.ForeTacVLA, obs: dict, seed: int = 0) -> torch.Tensor:
    return model.eval().sample_actions(obs, generator=gen(seed))


def loss_with(model, batch, progress, seed=0):
    return model.loss(batch, progress, generator=gen(seed))


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_trains_one_step_and_samples(variant):
    model = make_model(variant)
    cfg = model.cfg
    batch = make_batch(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = copy.deepcopy(model.state_dict())
    loss, metrics = loss_with(model, batch, 0.5)
    assert torch.isfinite(loss) and loss.item() > 0
    assert {"action_loss", "forecast_loss"} <= set(metrics) and all(isinstance(v, float) for v in metrics.values())
    assert (metrics["forecast_loss"] > 0) == (variant in FORECAST_VARIANTS)
    loss.backward()
    opt.step()
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, before[k])]
    assert len(changed) > 0.9 * len(before), "most parameters should receive gradient"
    actions = sample(model, batch)
    assert actions.shape == (3, cfg.horizon, cfg.action_dim) and torch.isfinite(actions).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_tactile_input_reaches_actions_only_for_tactile_variants(variant):
    model = make_model(variant)
    batch = make_batch(model.cfg)
    a0 = sample(model, batch)
    other = dict(batch, tactile=torch.rand(batch["tactile"].shape, generator=gen(1)))
    a1 = sample(model, other)
    if not model.cfg.uses_tactile:  # vla, act
        assert torch.equal(a0, a1)
    else:
        assert (a0 - a1).abs().max() > 1e-4


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("key", ["images", "instruction", "state"])
def test_images_instruction_state_reach_actions(variant, key):
    model = make_model(variant)
    batch = make_batch(model.cfg)
    a0 = sample(model, batch)
    if key == "images":
        changed = dict(batch, images=255 - batch["images"])
    elif key == "instruction":
        changed = dict(batch, instruction=["grasp the red eraser firmly"] * 3)
    else:
        changed = dict(batch, state=-batch["state"])
    assert (a0 - sample(model, changed)).abs().max() > 1e-4


@pytest.mark.parametrize("variant", FORECAST_VARIANTS)
def test_future_tokens_reach_action_expert(variant):
    """Shift the forecaster's output with a hook: the sampled actions must change."""
    model = make_model(variant)
    batch = make_batch(model.cfg)
    a0 = sample(model, batch)
    handle = model.forecaster.register_forward_hook(lambda mod, inp, out: out + 0.5)
    try:
        a1 = sample(model, batch)
    finally:
        handle.remove()
    assert (a0 - a1).abs().max() > 1e-4
    assert torch.equal(a0, sample(model, batch))


@pytest.mark.parametrize("variant", FORECAST_VARIANTS)
def test_curriculum_ground_truth_then_prediction(variant):
    model = make_model(variant).train()
    batch = make_batch(model.cfg)
    other = dict(batch, tactile_future=torch.rand(batch["tactile_future"].shape, generator=gen(1)))
    switch = model.cfg.curriculum_switch
    # Before the switch the ground-truth future feeds the future tokens: action loss depends on it.
    _, m0 = loss_with(model, batch, switch - 0.01)
    _, m1 = loss_with(model, other, switch - 0.01)
    assert m0["gt_future"] == 1.0 and abs(m0["action_loss"] - m1["action_loss"]) > 1e-6
    # After it the forecast feeds them: action loss no longer sees the ground truth, forecast loss does.
    _, m2 = loss_with(model, batch, switch + 0.01)
    _, m3 = loss_with(model, other, switch + 0.01)
    assert m2["gt_future"] == 0.0 and m2["action_loss"] == m3["action_loss"]
    assert abs(m2["forecast_loss"] - m3["forecast_loss"]) > 1e-6


@pytest.mark.parametrize("variant", FORECAST_VARIANTS)
def test_forecast_loss_targets_change_from_the_current_frame(variant):
    """forecast_loss = mean (ΔT̂ − (T_{t+o} − T_t))², with T_t the *last* frame of the history (Eq. 6-7)."""
    model = make_model(variant).train()
    batch = make_batch(model.cfg)
    seen = {}
    model.forecaster.register_forward_hook(lambda m, inp, out: seen.update(delta=out))
    _, metrics = loss_with(model, batch, 0.9)
    target = batch["tactile_future"] - batch["tactile"][:, -1:]
    assert metrics["forecast_loss"] == pytest.approx((seen["delta"] - target).pow(2).mean().item(), rel=1e-5)
    wrong = batch["tactile_future"] - batch["tactile"][:, :1]
    assert metrics["forecast_loss"] != pytest.approx((seen["delta"] - wrong).pow(2).mean().item(), rel=1e-3)


def test_sample_with_forecast_matches_the_separate_doors():
    model = make_model("foretac").eval()
    batch = make_batch(model.cfg)
    a, f = model.sample_with_forecast(batch, generator=gen(0))
    assert torch.equal(a, sample(model, batch)) and torch.allclose(f, model.forecast(batch))
    assert make_model("vla").eval().sample_with_forecast(batch, generator=gen(0))[1] is None


def test_forecast_shape_and_errors():
    model = make_model("foretac").eval()
    batch = make_batch(model.cfg)
    pred = model.forecast(batch)
    assert pred.shape == (3, 4, 2, 7, 4)
    # Eq. (7): T̂ = T_t + ΔT̂, with ΔT̂ the forecaster's output.
    _, _, delta = model._prefix(batch)
    assert torch.allclose(pred, batch["tactile"][:, -1:] + delta)
    with pytest.raises(ValueError, match="no tactile forecaster"):
        make_model("cross").forecast(batch)


def test_action_mask_excludes_steps_past_episode_end():
    """action_loss is the mean squared velocity error over the valid steps only (hand-computed here)."""
    model = make_model("vla").train()
    c = model.cfg
    batch = make_batch(c)
    batch["actions_mask"][0, 4:] = False
    batch["actions_mask"][1, 1:] = False
    seen = {}
    model.expert.register_forward_hook(lambda m, inp, out: seen.update(x_t=inp[0], t=inp[1], v=out))
    _, metrics = loss_with(model, batch, 0.5, seed=4)
    g = gen(4)
    u = torch.rand(3, generator=g)
    noise = torch.randn(batch["actions"].shape, generator=g)
    t = 0.999 * u.pow(1 / 1.5) + 0.001
    assert torch.allclose(seen["t"], t)
    assert torch.allclose(seen["x_t"], t[:, None, None] * noise + (1 - t[:, None, None]) * batch["actions"])
    err = (seen["v"] - (noise - batch["actions"])).pow(2).mean(-1)  # [B, H]
    m = batch["actions_mask"]
    assert metrics["action_loss"] == pytest.approx(err[m].mean().item(), rel=1e-5)
    assert metrics["action_loss"] != pytest.approx(err.mean().item(), rel=1e-3)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant,progress", [("foretac", 0.5), ("foretac", 0.9), ("vla", 0.5)])
def test_flow_samples_on_one_prefix_equal_the_batch_repeated(variant, progress):
    """k (t, ε) draws per observation on one prefix (the fast path) give the loss and the gradients of
    one draw each on the batch repeated k times, which recomputes the prefix for every copy (the naive
    path): both draw t and ε for k·B rows from the same generator, draw-major."""
    k = 3
    fast = make_model(variant, f"model.flow_samples={k}", "model.image_shift=0")
    naive = make_model(variant, "model.image_shift=0", seed=1)
    naive.load_state_dict(fast.state_dict())
    batch = make_batch(fast.cfg, B=2)
    batch["actions_mask"][1, 5:] = False  # a chunk past its episode's end
    repeated = {key: (val.repeat(k, *([1] * (val.dim() - 1))) if torch.is_tensor(val) else val * k)
                for key, val in batch.items()}
    losses = []
    for model, b in ((fast, batch), (naive, repeated)):
        model.train().zero_grad()
        loss, metrics = loss_with(model, b, progress, seed=4)
        loss.backward()
        losses.append((loss.item(), metrics["action_loss"], metrics["forecast_loss"]))
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    for (name, p_fast), p_naive in zip(fast.named_parameters(), naive.parameters()):
        if p_fast.grad is not None:
            assert torch.allclose(p_fast.grad, p_naive.grad, rtol=1e-4, atol=1e-7), name
    one = make_model(variant, "model.image_shift=0")  # and k = 1 is another loss, not the same draws
    assert loss_with(one.train(), batch, progress, seed=4)[1]["action_loss"] != pytest.approx(losses[0][1], rel=1e-3)


def test_attention_matches_naive_reference():
    attn = seeded(0, lambda: foretac.Attention(16, 4, ctx_dim=8))
    g = gen(1)
    x, ctx = torch.randn(2, 5, 16, generator=g), torch.randn(2, 7, 8, generator=g)
    mask = torch.tensor([[1, 1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1, 1]], dtype=torch.bool)
    q = attn.q(x).view(2, 5, 4, 4).transpose(1, 2)
    k, v = attn.kv(ctx).view(2, 7, 2, 4, 4).permute(2, 0, 3, 1, 4)
    scores = q @ k.transpose(-1, -2) / math.sqrt(4)
    scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
    ref = attn.out((scores.softmax(-1) @ v).transpose(1, 2).reshape(2, 5, 16))
    assert torch.allclose(attn(x, ctx=ctx, mask=mask), ref, atol=1e-5)


@pytest.mark.parametrize("conditioning", ["time", "time+instruction"])
def test_cached_prefix_sampler_matches_naive_euler(conditioning):
    """sample_actions reuses the prefix keys/values and precomputes every step's modulations; a loop
    that recomputes everything must agree."""
    model = make_model("foretac", f"model.expert_conditioning={conditioning}").eval()
    if model.expert.task_in is not None:  # away from its zero start, so the instruction matters
        with torch.no_grad():
            model.expert.task_in.weight.normal_(0, 0.5, generator=gen(7))
    c = model.cfg
    batch = make_batch(c)
    fast = sample(model, batch, seed=3)
    x = torch.randn((3, c.horizon, c.action_dim), generator=gen(3))
    with torch.no_grad():
        for i in range(c.flow_steps):
            prefix, pmask, _ = model._prefix(batch)
            t = torch.full((3,), 1.0 - i / c.flow_steps)
            task = model._task(batch, prefix.device)  # None without the instruction conditioning
            x = x - (1.0 / c.flow_steps) * model.expert(x, t, model.expert.prefix_kv(prefix), pmask, task=task)
    assert torch.allclose(fast, x, atol=1e-5)


def test_instruction_conditioned_expert_starts_as_time_only_and_reads_the_instruction():
    """expert_conditioning time+instruction: zero-initialized, the expert is the time-only one with the
    same weights; once its instruction layer is trained, the instruction alone (same prefix, time and
    x_t) changes the velocity, and only through the modulations."""
    plain = make_model("foretac", "model.expert_conditioning=time").eval()
    cond = make_model("foretac", "model.expert_conditioning=time+instruction").eval()
    missing, unexpected = cond.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and sorted(missing) == ["expert.task_in.bias", "expert.task_in.weight"]
    batch = make_batch(cond.cfg)
    assert torch.allclose(sample(cond, batch, seed=1), sample(plain, batch, seed=1), atol=1e-6)
    assert torch.allclose(loss_with(cond, batch, 0.9, seed=2)[0], loss_with(plain, batch, 0.9, seed=2)[0], atol=1e-6)
    with torch.no_grad():
        cond.expert.task_in.weight.normal_(0, 0.5, generator=gen(2))
        prefix, pmask, _ = cond._prefix(batch)
        kv = cond.expert.prefix_kv(prefix)
        x, t = torch.randn(3, cond.cfg.horizon, cond.cfg.action_dim, generator=gen(4)), torch.full((3,), 0.5)
        v = cond.expert(x, t, kv, pmask, task=cond._task(batch, prefix.device))  # [3, H, A]
        swapped = {**batch, "instruction": ["unscrew the cap"] * 3}
        v2 = cond.expert(x, t, kv, pmask, task=cond._task(swapped, prefix.device))
        assert torch.allclose(v[2], v2[2], atol=1e-6) and not torch.allclose(v[0], v2[0], atol=1e-3)
        with pytest.raises(ValueError, match="needs the instruction"):
            cond.expert(x, t, kv, pmask)


def test_instruction_conditioning_trains_from_its_zero_start_also_under_lora():
    """The loss reaches the instruction layer from its zero start (the gradient is dL/dcond ⊗ the
    embedding); under LoRA it is new, like the tactile modules, so it trains fully; an init
    checkpoint whose expert reads the instruction does not load into one that does not."""
    for extra in ((), ("model.lora_rank=4",)):
        model = make_model("foretac", "model.expert_conditioning=time+instruction", *extra).train()
        assert type(model.expert.task_in) is torch.nn.Linear
        assert model.expert.task_in.weight.requires_grad and model.expert.task_in.bias.requires_grad
        loss, _ = loss_with(model, make_batch(model.cfg), 0.9)
        loss.backward()
        assert model.expert.task_in.weight.grad.abs().sum() > 0
    cond = make_model("foretac", "model.expert_conditioning=time+instruction")
    time_only = make_model("foretac", "model.expert_conditioning=time")
    with pytest.raises(UserError, match="reads the instruction"):
        time_only.load_init(cond.state_dict())
    loaded, fresh = cond.load_init(time_only.state_dict())  # the other way: it starts fresh
    assert sorted(fresh) == ["expert.task_in.bias", "expert.task_in.weight"]


def test_a_checkpoint_written_before_expert_conditioning_loads_as_time_only(tmp_path):
    """Checkpoints whose config lacks the key were trained with the time-only expert; they load as one
    (the default is now time+instruction, whose extra layer they lack)."""
    cfg = make_cfg("foretac", "model.expert_conditioning=time")
    model = seeded(0, lambda: foretac.build_model(cfg))
    norm = {"state_q01": torch.zeros(7), "state_q99": torch.ones(7), "action_q01": torch.zeros(7),
            "action_q99": torch.ones(7)}
    foretac.save_checkpoint(tmp_path / "old.pt", model, cfg, norm, 0)
    ck = torch.load(tmp_path / "old.pt", weights_only=True)
    del ck["config"]["model"]["expert_conditioning"]
    torch.save(ck, tmp_path / "old.pt")
    loaded, back, _ = foretac.load_checkpoint(tmp_path / "old.pt")
    assert back.model.expert_conditioning == "time" and loaded.expert.task_in is None
    assert make_cfg("foretac").model.expert_conditioning == "time+instruction"  # what a new run gets


def test_tactile_encoder_uses_change_from_first_frame():
    """A constant offset over the window changes the absolute half only; the MLP input shows both halves."""
    cfg = make_cfg("foretac").model
    enc = seeded(0, lambda: foretac.TactileEncoder(cfg))
    seen = {}
    enc.mlp[0].register_forward_hook(lambda m, inp, out: seen.update(x=inp[0]))
    tac = torch.rand(1, cfg.tactile_history, 2, 7, 4, generator=gen(1))
    enc(tac)
    x = seen["x"].view(2, cfg.tactile_history, 2, 7, 4)
    assert torch.equal(x[0], tac[0])
    assert torch.allclose(x[1], tac[0] - tac[0, :1])


def test_bidirectional_fusion_reads_unrefined_inputs():
    """Eq. (3) z_Tac,r = CrossAttn(Q=z_Tac, K=V=z_VL) and Eq. (4) z_VL,r = CrossAttn(Q=z_VL, K=V=z_Tac) both
    read the *unrefined* tokens: each output equals its cross-attention block applied to the raw inputs,
    which a sequential fusion (one direction fed the other's refined tokens) does not give."""
    cfg = make_cfg("foretac").model
    fusion = seeded(0, lambda: foretac.BidirectionalFusion(cfg, bidirectional=True))
    g = gen(1)
    z_vl, z_tac = torch.randn(2, 6, cfg.width, generator=g), torch.randn(2, 3, cfg.width, generator=g)
    mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])  # the second sample has 2 padded tokens
    vl_r, tac_r = fusion(z_vl, mask, z_tac)
    assert torch.equal(tac_r, fusion.tac_from_vl(z_tac, z_vl, mask))  # Eq. (3)
    assert torch.equal(vl_r, fusion.vl_from_tac(z_vl, z_tac))  # Eq. (4)
    # each direction reads the other modality
    vl_r2, tac_r2 = fusion(torch.randn(z_vl.shape, generator=g), mask, z_tac)
    assert not torch.allclose(tac_r, tac_r2)
    vl_r3, _ = fusion(z_vl, mask, torch.randn(z_tac.shape, generator=g))
    assert not torch.allclose(vl_r, vl_r3)
    single = seeded(0, lambda: foretac.BidirectionalFusion(cfg, bidirectional=False))
    assert single.tac_from_vl is None and torch.equal(single(z_vl, mask, z_tac)[1], z_tac)


def test_tokenizer_handles_unknown_words_and_is_stable():
    tok = foretac.Tokenizer(vocab_size=64, max_tokens=6)
    ids, mask = tok(["Insert the PEG!", "zxqv-unknownword ünïcode 42 a b c d e f g"])
    assert ids.shape == (2, 6) and mask.tolist()[0] == [True] * 3 + [False] * 3 and mask[1].all()
    assert ((ids >= 0) & (ids < 64)).all()
    assert torch.equal(tok(["insert the peg"])[0][0, :3], ids[0, :3])
    import zlib
    assert ids[0, 2].item() == 1 + zlib.crc32(b"peg") % 63  # the bucket of a word, by hand
    # a text seen before (remembered) and one seen with a full memory give what a fresh tokenizer gives
    fresh = foretac.Tokenizer(vocab_size=64, max_tokens=6)
    tok.CACHE = len(tok._rows)
    texts = ["Insert the PEG!", "wipe the board", "Insert the PEG!"]
    assert torch.equal(tok(texts)[0], fresh(texts)[0]) and "wipe the board" not in tok._rows
    assert tok([])[0].shape == (0, 6)


def test_state_discretized_into_256_bins():
    cfg = make_cfg().model
    bb = seeded(0, lambda: foretac.VLBackbone(cfg))
    bins = bb.discretize_state(torch.tensor([[-1.0, -0.999, 0.0, 0.999, 1.0, 5.0, -5.0]]))
    assert bins.tolist() == [[0, 0, 128, 255, 255, 255, 0]]


# ---------------------------------------------------------------------------------------------
def test_overfit_one_batch():
    model = make_model("foretac").train()
    batch = make_batch(model.cfg, B=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    g = gen(0)
    for step in range(250):
        loss, _ = model.loss(batch, 0.9, generator=g)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    losses = [model.loss(batch, 0.9, generator=g)[0].item() for _ in range(20)]
    assert sum(losses) / len(losses) < first / 5, (first, losses)


def test_sampler_reproduces_toy_target():
    """Trained on two observations with distinct fixed chunks, sampling must return each chunk."""
    model = make_model("vla").train()
    c = model.cfg
    batch = make_batch(c, B=2)
    tt = torch.linspace(0, 1, c.horizon)[:, None]
    target = torch.stack([torch.sin(3 * tt + torch.arange(c.action_dim)) * 0.8,
                          -0.5 + 0.0 * tt.expand(-1, c.action_dim)])  # [2, H, A]
    batch["actions"] = target
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    g = gen(0)
    big = {k: (v.repeat(16, *[1] * (v.dim() - 1)) if torch.is_tensor(v) else v * 16) for k, v in batch.items()}
    for _ in range(400):
        loss, _ = model.loss(big, 0.9, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = sample(model, batch, seed=5)
    baseline = (target - target.mean((0, 1))).pow(2).mean().item()
    assert (out - target).pow(2).mean().item() < 0.05 * baseline


def test_same_seed_same_result():
    m1, m2 = make_model("foretac", seed=7), make_model("foretac", seed=7)
    batch = make_batch(m1.cfg)
    l1, _ = loss_with(m1, batch, 0.3, seed=1)
    l2, _ = loss_with(m2, batch, 0.3, seed=1)
    assert l1.item() == l2.item()
    assert torch.equal(sample(m1, batch, seed=2), sample(m2, batch, seed=2))
    assert not torch.equal(sample(m1, batch, seed=2), sample(m1, batch, seed=3))


def test_lora_freezes_base_and_starts_equal():
    base = make_model("vla")
    lora = make_model("foretac", "model.lora_rank=4", seed=1)
    loaded, fresh = lora.load_init(base.state_dict())
    def pretrained(name: str) -> bool:  # the base's parts; the expert's instruction layer is new, like touch
        return name.startswith(("backbone.", "expert.")) and not name.startswith("expert.task_in.")

    assert loaded and all("lora_" in k or not pretrained(k) for k in fresh)
    for name, p in lora.named_parameters():
        assert p.requires_grad == ("lora_" in name or not pretrained(name)), name
    # right after wrapping (B = 0), the adapted backbone + expert equal the base model's
    batch = make_batch(base.cfg)
    vla_lora = make_model("vla", "model.lora_rank=4", seed=2)
    vla_lora.load_init(base.state_dict())
    assert torch.allclose(sample(base, batch), sample(vla_lora, batch), atol=1e-6)
    # and training moves only adapters (+ new modules)
    opt = torch.optim.AdamW([p for p in lora.parameters() if p.requires_grad], lr=1e-2)
    before = {k: v.clone() for k, v in lora.state_dict().items()}
    loss, _ = loss_with(lora.train(), batch, 0.5)
    loss.backward()
    opt.step()
    for k, v in lora.state_dict().items():
        if pretrained(k) and "lora_" not in k:
            assert torch.equal(v, before[k]), k
    assert any(not torch.equal(v, before[k]) for k, v in lora.state_dict().items() if "lora_B" in k)


def test_load_init_rejects_incompatible_backbone():
    small = make_model("vla")
    wide = make_model("vla", "model.width=64", "model.expert_width=64")
    with pytest.raises(UserError, match="does not fit"):
        wide.load_init(small.state_dict())
    # a backbone or expert tensor the model lacks would be dropped silently: refused, with the reason
    deep = make_model("vla", "model.vl_layers=3")
    with pytest.raises(UserError, match="no place in this model.*same backbone and expert config"):
        small.load_init(deep.state_dict())
    adapted = make_model("vla", "model.lora_rank=4")
    with pytest.raises(UserError, match="LoRA adapters"):
        small.load_init(adapted.state_dict())
    # modules outside backbone and expert may be left out: a vla takes a foretac's shared parts, and only those
    tactile = make_model("foretac", seed=3)
    loaded, fresh = small.load_init(tactile.state_dict())
    assert not fresh and sorted(loaded) == sorted(small.state_dict())
    assert any(k not in small.state_dict() for k in tactile.state_dict())
    assert all(torch.equal(v, tactile.state_dict()[k]) for k, v in small.state_dict().items())


# ---------------------------------------------------------------------------------------------
def test_checkpoint_round_trip(tmp_path):
    cfg = make_cfg("gate")
    model = make_model("gate")
    norm = {"state_q01": torch.zeros(7), "state_q99": torch.ones(7)}
    path = tmp_path / "ck.pt"
    foretac.save_checkpoint(path, model, cfg, norm, step=12)
    loaded, cfg2, ck = foretac.load_checkpoint(path)
    assert cfg2 == cfg and ck["step"] == 12 and torch.equal(ck["normalizer"]["state_q99"], torch.ones(7))
    assert ck["format"] == foretac.CHECKPOINT_FORMAT and foretac.checkpoint_config(foretac.read_checkpoint(path)) == cfg
    batch = make_batch(cfg.model)
    assert torch.equal(sample(model, batch), sample(loaded, batch))
    assert not list(tmp_path.glob("*.tmp"))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        foretac.read_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="corrupted"):
        foretac.read_checkpoint(bad)
    torch.save({"weights": torch.zeros(1)}, tmp_path / "foreign.pt")  # a torch file, not ours
    with pytest.raises(UserError, match="not a foretac checkpoint"):
        foretac.read_checkpoint(tmp_path / "foreign.pt")
    # weights of one variant under another variant's config
    cfg = make_cfg("foretac")
    foretac.save_checkpoint(tmp_path / "a.pt", make_model("vla"), cfg, {}, step=0)
    with pytest.raises(UserError, match="does not fit"):
        foretac.load_checkpoint(tmp_path / "a.pt")
    # the same names with other shapes: a wider stem under a narrower config
    foretac.save_checkpoint(tmp_path / "b.pt", make_model("vla", "model.stem_channels=[8, 16, 32]"),
                            make_cfg("vla", "model.stem_channels=[4, 8, 16]"), {}, step=0)
    with pytest.raises(UserError, match="does not fit its own config .*has shape"):
        foretac.load_checkpoint(tmp_path / "b.pt")


def test_checkpoint_of_another_format_is_refused(tmp_path):
    """A checkpoint whose format differs from CHECKPOINT_FORMAT is a UserError that says to retrain."""
    cfg = make_cfg("vla")
    path = tmp_path / "old.pt"
    foretac.save_checkpoint(path, make_model("vla"), cfg, {}, step=3)
    ck = torch.load(path, weights_only=True)
    ck["format"] = foretac.CHECKPOINT_FORMAT - 1
    torch.save(ck, path)
    for read in (foretac.read_checkpoint, foretac.load_checkpoint):
        with pytest.raises(UserError, match=f"has format {ck['format']} .*retrain the model with this code"):
            read(path)


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(UserError, match="model.widht"):
        load_config(SMOKE, ["model.widht=3"])
    with pytest.raises(UserError, match="model.width"):
        load_config(SMOKE, ["model.width=wide"])
    with pytest.raises(UserError, match="variant"):
        load_config(SMOKE, ["model.variant=magic"])
    with pytest.raises(UserError, match="patch_size"):
        load_config(SMOKE, ["model.patch_size=5"])
    with pytest.raises(UserError, match="multiple of 16"):  # four stride-2 convolutions need patch 16k
        load_config(SMOKE, ["model.patch_size=8", "model.image_size=64", "model.stem_channels=[4, 4, 4, 4]"])
    with pytest.raises(UserError, match="stem_channels"):
        load_config(SMOKE, ["model.stem_channels=[]"])
    p = tmp_path / "c.yaml"
    p.write_text("trian:\n  steps: 3\n")
    with pytest.raises(UserError, match="trian"):
        load_config(p)
    with pytest.raises(UserError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    cfg = load_config(SMOKE, ["train.steps=7", "model.forecast_offsets=[1, 2]"])
    assert cfg.train.steps == 7 and cfg.model.forecast_offsets == (1, 2)


@pytest.mark.parametrize("key", sorted(config.MODEL_INT_RANGES))
def test_every_integer_model_field_is_refused_just_outside_its_range(key):
    """One below the low end and one above the high end of each bound: a sentence naming the key and value."""
    lo, hi, _ = config.MODEL_INT_RANGES[key]
    for value in (lo - 1, hi + 1, 10 ** 9):
        with pytest.raises(UserError, match=rf"invalid config section model: .*\b{key} {value} must lie in {lo}\.\.{hi}"):
            load_config(SMOKE, [f"model.{key}={value}"])


@pytest.mark.parametrize("override, words", [
    ("model.forecast_loss_weight=.nan", "forecast_loss_weight nan must be a finite number >= 0"),
    ("model.forecast_loss_weight=-1", "forecast_loss_weight -1.0 must be"),
    ("model.lora_alpha=.nan", "lora_alpha nan must lie in (0, 1024]"),
    ("model.lora_alpha=0", "lora_alpha 0.0 must lie"),
    ("model.lora_alpha=1e9", "lora_alpha 1000000000.0 must lie"),
    ("model.lora_rank=33", "lora_rank 33 must lie in 0..32"),  # smoke: width = expert_width = 32
    ("model.forecast_offsets=[5, 0]", "forecast_offsets [5, 0] must be"),
    ("model.forecast_offsets=[601]", "forecast_offsets [601] must be"),
    ("model.stem_channels=[8, 2000]", "stem_channels [8, 2000] must be"),
    ("model.vision_stem=patch", None),  # accepted: 32/16 = 2x2 tokens
    ("model.curriculum_switch=.nan", "curriculum_switch nan"),
    ("train.seed=-1", "seed -1 must lie in 0..4294967295"),
    ("train.batch_size=4097", "batch_size 4097 must lie in 1..4096"),
    ("train.weight_decay=.nan", "weight_decay nan must lie in [0, 1]"),
    ("train.weight_decay=1.5", "weight_decay 1.5 must lie in [0, 1]"),
    ("eval.trials=0", "trials 0 must lie in 1..10000"),
    ("eval.trials=10001", "trials 10001 must lie in 1..10000"),
    ("eval.seed=-1", "seed -1 must lie in 0..4294967295"),
    ("eval.seed=4294967296", "seed 4294967296 must lie"),
])
def test_config_numbers_out_of_range_are_refused(override, words):
    if words is None:
        load_config(SMOKE, [override])
        return
    section = override.split(".")[0]
    with pytest.raises(UserError, match=f"invalid config section {section}: .*" + re.escape(words)):
        load_config(SMOKE, [override])


def test_config_accepts_the_ends_of_its_ranges():
    """The bounds are inclusive where a value is meaningful: no layers before the fusion, no forecast
    loss, no weight decay, the most trials and the largest seed."""
    cfg = load_config(SMOKE, ["model.vit_layers=0", "model.vl_layers=0", "model.forecast_loss_weight=0",
                              "model.lora_rank=32", "model.lora_alpha=1024", "train.weight_decay=0",
                              "train.seed=4294967295", "train.batch_size=4096", "eval.trials=10000", "eval.seed=0"])
    assert cfg.model.vit_layers == 0 and cfg.eval.trials == 10_000


def test_too_many_tokens_per_view_are_refused():
    """64/1 = 4096 tokens per view would make attention's memory explode; 64/2 = 1024 is the limit."""
    with pytest.raises(UserError, match="gives 4096 tokens per view"):
        load_config(SMOKE, ["model.vision_stem=patch", "model.image_size=64", "model.patch_size=1"])
    assert load_config(SMOKE, ["model.vision_stem=patch", "model.image_size=64", "model.patch_size=2"]).model.patch_size == 2


def test_default_config_file_matches_dataclass_defaults():
    """configs/default.yaml documents the defaults; it must not drift from the dataclasses."""
    assert load_config(SMOKE.parent / "default.yaml") == Config()


def test_config_module_imports_only_the_standard_library_and_common():
    """config.py stays torch- and numpy-free, so `cli.py --help` and the simulator do not load the model."""
    tree = ast.parse(Path(config.__file__).read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert names - {"__future__", "common"} <= set(sys.stdlib_module_names), names


def test_variant_names_are_the_shared_list():
    """ModelConfig.variant is typed with common.Variant: every shared name builds, any other is refused."""
    assert [make_cfg(v).model.variant for v in VARIANTS] == list(VARIANTS)
    with pytest.raises(UserError, match="allowed values"):
        make_cfg("magic")


def test_bad_observation_shapes_raise():
    model = make_model("foretac").eval()
    batch = make_batch(model.cfg)
    with pytest.raises(ValueError, match="tactile"):
        model.sample_actions(dict(batch, tactile=batch["tactile"][:, :3]), generator=gen(0))
    with pytest.raises(ValueError, match="images"):
        model.sample_actions(dict(batch, images=batch["images"].float()), generator=gen(0))


# ---------------------------------------------------------------------------------------------
def test_random_shift_translates_each_view_within_the_pad():
    """Every view is its input moved by one integer (dy, dx) in [-pad, pad]², edges repeated; values untouched."""
    B, V, C, Hi, Wi, pad = 4, 2, 3, 12, 12, 2
    img = torch.randint(0, 256, (B, V, C, Hi, Wi), dtype=torch.uint8, generator=gen(1))
    out = foretac.random_shift(img, pad, gen(2))
    assert out.dtype == torch.uint8 and out.shape == img.shape
    offsets = set()
    for b in range(B):
        for v in range(V):
            found = [(dy, dx) for dy in range(-pad, pad + 1) for dx in range(-pad, pad + 1)
                     if torch.equal(out[b, v], img[b, v][:, (torch.arange(Hi) + dy).clamp(0, Hi - 1)][:, :, (torch.arange(Wi) + dx).clamp(0, Wi - 1)])]
            assert len(found) == 1, (b, v)
            offsets.add(found[0])
    assert len(offsets) > 1  # the views get different offsets
    assert torch.equal(foretac.random_shift(img, 0), img)


def test_image_shift_only_in_training():
    """The augmentation changes the training loss but never the evaluation path."""
    model = make_model("vla", "model.image_shift=3")
    batch = make_batch(model.cfg)
    model.train()
    with_shift = loss_with(model, batch, 0.5, seed=3)[1]["action_loss"]
    model.cfg.image_shift = 0
    without = loss_with(model, batch, 0.5, seed=3)[1]["action_loss"]
    assert with_shift != pytest.approx(without, rel=1e-6)
    model.eval()
    assert loss_with(model, batch, 0.5, seed=3)[1]["action_loss"] == pytest.approx(without, rel=1e-6)
    model.cfg.image_shift = 3
    assert loss_with(model, batch, 0.5, seed=3)[1]["action_loss"] == pytest.approx(without, rel=1e-6)


@pytest.mark.parametrize("stem", ["conv", "conv4", "patch"])
def test_vision_stem_tokens_see_their_own_patch(stem):
    """One token per patch and view, in row-major order; changing one patch changes its own token and
    only the tokens whose receptive field reaches it, never the other view.

    A conv stem of n stride-2 3×3 convolutions (padding 1) gives token (r, c) the pixels from
    2^n − 1 above / left of its patch to its patch's end, so a change in patch (0, 2) reaches tokens
    (0..1, 2..3); the linear patch embedding sees its own patch only.
    """
    extra = ["model.stem_channels=[4, 8, 8, 16]"] if stem == "conv4" else []
    cfg = make_cfg("vla", f"model.vision_stem={stem.rstrip('4')}", "model.image_size=64", *extra).model
    enc = seeded(0, lambda: foretac.VisionEncoder(cfg).eval())
    enc.blocks = torch.nn.ModuleList()  # the stem and embeddings only, before attention mixes tokens
    img = torch.randint(0, 256, (1, cfg.n_cams, 3, cfg.image_size, cfg.image_size), dtype=torch.uint8,
                        generator=gen(1))
    p, side = cfg.patch_size, cfg.image_size // cfg.patch_size  # 16-pixel patches, 4 × 4 per view
    z = enc(img)
    assert z.shape == (1, cfg.n_cams * side ** 2, cfg.width)
    img2 = img.clone()
    img2[0, 0, :, :p, 2 * p:3 * p] = 255 - img2[0, 0, :, :p, 2 * p:3 * p]  # patch (row 0, column 2)
    d = (enc(img2) - z).norm(dim=-1)[0]  # [V·P]
    changed = {i for i in range(len(d)) if d[i] > 0}
    reach = {2} if stem == "patch" else {r * side + c for r in (0, 1) for c in (2, 3)}
    assert 2 in changed and changed <= reach, sorted(changed)  # nothing of view 1 (tokens ≥ side²)


def test_spatial_softmax_returns_the_peak_the_centre_and_the_midpoint():
    """A one-hot map gives its pixel's coordinates (u along columns, v along rows, pixel centres at
    linspace(-1, 1)); a flat map the centre; two equal peaks their midpoint; a cooler softmax less."""
    h = torch.full((1, 3, 5, 9), -1e4)
    h[0, 0, 0, 8] = 0.0  # top right
    h[0, 1, 4, 0] = 0.0  # bottom left
    h[0, 2, 2, 2] = h[0, 2, 2, 3] = 0.0  # two neighbours on the middle row: columns -0.5 and -0.25
    uv = foretac.spatial_softmax(h, torch.zeros(()))
    assert torch.allclose(uv[0], torch.tensor([[1.0, -1.0], [-1.0, 1.0], [-0.375, 0.0]]), atol=1e-6)
    assert foretac.spatial_softmax(torch.zeros(2, 4, 6, 6), torch.zeros(())).abs().max() < 1e-6
    ramp = torch.arange(9.0).expand(1, 1, 5, 9)  # brighter to the right
    u_cool, u_hot = (foretac.spatial_softmax(ramp, torch.tensor(b))[0, 0, 0] for b in (-3.0, 1.0))
    assert 0 < u_cool < u_hot < 1


def test_keypoint_token_follows_a_shifted_object_of_its_view():
    """With vision_keypoints, each view gets one more token (after its patches) made from the stem's
    keypoints: moving a bright square a few pixels within one patch moves the keypoints of its own view
    (so the token changes), not the other view's; with 0 keypoints the layout is the plain one."""
    cfg = make_cfg("vla", "model.image_size=64", "model.vision_keypoints=4").model
    enc = seeded(0, lambda: foretac.VisionEncoder(cfg).eval())
    side, V = cfg.image_size // cfg.patch_size, cfg.n_cams
    img = torch.zeros(1, V, 3, 64, 64, dtype=torch.uint8)
    img[0, 1, :, 20:26, 18:24] = 255  # view 1: a 6-px square inside patch (1, 1)
    shifted = torch.roll(img, 6, dims=-1)  # 6 px to the right, still inside patch (1, 1)
    assert enc(img).shape == (1, V * (side ** 2 + 1), cfg.width)

    def keypoints(x):  # [V, Kp, 2]: the stem up to the keypoints' map, their heads, the spatial softmax
        feat = enc.stem[:enc.kp_at](foretac.normalize_images(x, cfg.image_norm)[0])
        return foretac.spatial_softmax(enc.kp_conv(feat), enc.kp_log_beta)

    a, b = keypoints(img), keypoints(shifted)
    assert torch.equal(a[0], b[0])  # view 0 is unchanged
    assert (b[1, :, 0] - a[1, :, 0]).abs().max() > 1e-3  # view 1's keypoints moved along u
    z_a, z_b = enc(img)[0].view(V, -1, cfg.width), enc(shifted)[0].view(V, -1, cfg.width)
    assert (z_a[1, -1] - z_b[1, -1]).norm() > 0 and torch.equal(z_a[0], z_b[0])
    plain = make_cfg("vla", "model.image_size=64").model
    assert foretac.VisionEncoder(plain)(img).shape == (1, V * side ** 2, cfg.width)
    with pytest.raises(UserError, match="vision_keypoints 4 needs vision_stem 'conv'"):
        make_cfg("vla", "model.vision_stem=patch", "model.vision_keypoints=4")


def test_keypoint_readout_trains():
    """One optimizer step of a model with keypoints moves the keypoint heads (gradient reaches them)."""
    model = make_model("foretac", "model.vision_keypoints=4")
    batch = make_batch(model.cfg)
    loss, _ = model.loss(batch, 0.5, generator=gen(0))
    loss.backward()
    enc = model.backbone.vision
    assert enc.kp_conv.weight.grad.abs().sum() > 0 and enc.kp_log_beta.grad is not None


def test_per_image_normalization_makes_the_encoder_blind_to_a_gain():
    """model.image_norm=per_image: views at 0.3 of their brightness (the low_light condition's gain, without
    its noise) enter the encoder nearly as they were and give nearly the same tokens; with the fixed
    normalization they do not; a uniform view enters as zeros, not as amplified rounding."""
    img = torch.randint(0, 256, (2, 2, 3, 32, 32), generator=gen(0), dtype=torch.uint8)  # [B, V, C, Hi, Wi]
    dark = (img.float() * 0.3).round().to(torch.uint8)
    x, x_dark = foretac.normalize_images(img, "per_image"), foretac.normalize_images(dark, "per_image")
    assert x.shape == img.shape and (x - x_dark).abs().max() < 0.1
    assert x.mean(dim=(2, 3, 4)).abs().max() < 1e-4 and (x.std(dim=(2, 3, 4)) - 1).abs().max() < 0.02
    assert (foretac.normalize_images(img, "fixed") - foretac.normalize_images(dark, "fixed")).abs().max() > 1.0
    flat = torch.full((1, 1, 3, 8, 8), 77, dtype=torch.uint8)
    assert torch.equal(foretac.normalize_images(flat, "per_image"), torch.zeros(1, 1, 3, 8, 8))
    diffs = {}
    for mode in ("fixed", "per_image"):
        cfg = make_cfg("vla", f"model.image_norm={mode}").model
        enc = seeded(0, lambda: foretac.VisionEncoder(cfg).eval())
        size = cfg.image_size
        a = torch.nn.functional.interpolate(img[:, 0].float(), size=size).round().to(torch.uint8)[:, None]
        a = a.expand(-1, cfg.n_cams, -1, -1, -1)
        a_dark = (a.float() * 0.3).round().to(torch.uint8)
        with torch.no_grad():
            diffs[mode] = float((enc(a) - enc(a_dark)).norm() / enc(a).norm())
    assert diffs["per_image"] < 0.2 * diffs["fixed"], diffs
    with pytest.raises(UserError, match="image_norm"):
        make_cfg("vla", "model.image_norm=auto")


@pytest.mark.parametrize("encoding", ["linear", "bins", "bins+linear"])
def test_state_within_one_bin_reaches_the_prefix_only_with_a_linear_state_encoding(encoding):
    """Two states in the same 256-bin cell differ in z_VL only through the continuous part."""
    cfg = make_cfg("vla", f"model.state_encoding={encoding}").model
    bb = seeded(0, lambda: foretac.VLBackbone(cfg).eval())
    assert (bb.state_emb is not None) == ("bins" in encoding)
    images = torch.zeros(1, cfg.n_cams, 3, cfg.image_size, cfg.image_size, dtype=torch.uint8)
    s = torch.full((1, cfg.state_dim), 0.09)
    s2 = s + 0.002  # bin width is 2/256 ≈ 0.0078
    assert torch.equal(bb.discretize_state(s), bb.discretize_state(s2))
    z, _ = bb(images, ["lift the chip"], s)
    z2, _ = bb(images, ["lift the chip"], s2)
    assert torch.allclose(z, z2) == (encoding == "bins")
    z3, _ = bb(images, ["lift the chip"], s + 0.5)  # another bin: every encoding sees it
    assert not torch.allclose(z, z3)


# ---------------------------------------------------------------------------------------------
# ACT (act.py)
# ---------------------------------------------------------------------------------------------
def test_act_kl_is_zero_at_the_prior_and_matches_the_closed_form():
    zero = torch.zeros(4, 3)
    assert act.kl_to_standard_normal(zero, zero).item() == 0.0
    # one dim off: KL(N(1, 1) || N(0, 1)) = 1/2; KL(N(0, e) || N(0, 1)) = (e - 1 - 1)/2 per dim
    mu = torch.tensor([[1.0, 0.0, 0.0]])
    assert act.kl_to_standard_normal(mu, torch.zeros(1, 3)).item() == pytest.approx(0.5)
    logvar = torch.tensor([[1.0, 0.0, 0.0]])
    assert act.kl_to_standard_normal(torch.zeros(1, 3), logvar).item() == pytest.approx((math.e - 2) / 2)


def test_act_ignores_padded_steps_and_samples_at_the_prior_mean():
    model = make_model("act", "model.act_kl_weight=0.5").train()
    cfg = model.cfg
    batch = make_batch(cfg)
    mask = torch.ones(3, cfg.horizon, dtype=torch.bool)
    mask[:, cfg.horizon // 2:] = False
    batch["actions_mask"] = mask
    # the loss is L1 + beta·KL, and what lies past the episode end enters neither the L1 nor the posterior
    loss, m = loss_with(model, batch, 0.5)
    assert loss.item() == pytest.approx(m["action_loss"] + 0.5 * m["kl"], rel=1e-5) and m["kl"] > 0
    changed = batch["actions"].clone()
    changed[:, cfg.horizon // 2:] += 100.0
    assert loss_with(model, dict(batch, actions=changed), 0.5)[0].item() == pytest.approx(loss.item(), rel=1e-6)
    changed = batch["actions"].clone()
    changed[:, 0] += 1.0
    assert loss_with(model, dict(batch, actions=changed), 0.5)[0].item() != pytest.approx(loss.item(), rel=1e-4)
    # rollout: z = 0, so the chunk is deterministic and is the decoder's output at the prior's mean
    model.eval()
    a = model.sample_actions(batch, generator=gen(0))
    assert torch.equal(a, model.sample_actions(batch, generator=gen(1)))
    with torch.no_grad():
        assert torch.allclose(a, model.decode(batch, torch.zeros(3, cfg.act_latent)))
        assert not torch.allclose(a, model.decode(batch, torch.ones(3, cfg.act_latent)), atol=1e-4)


def test_act_rolls_out_as_published_unless_overridden():
    assert (make_cfg("act").eval.replan, make_cfg("act").eval.ensemble) == (1, 0.01)
    assert make_cfg("act", "eval.replan=3").eval.replan == 3
    assert (make_cfg("foretac").eval.replan, make_cfg("foretac").eval.ensemble) == (4, 0.0)  # smoke.yaml's own
    with pytest.raises(ValueError, match="LoRA"):
        ModelConfig(variant="act", lora_rank=4)
    with pytest.raises(ValueError, match="act_kl_weight"):
        ModelConfig(act_kl_weight=float("nan"))
