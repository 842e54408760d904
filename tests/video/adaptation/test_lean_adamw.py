"""The memory-lean AdamW: the same update as torch.optim.AdamW (bit for bit with fp32 state), and
within stated tolerances with bf16 / 8-bit moments, on plain layers and through ICAdapt."""

import pytest
import torch
from torch import nn

from anymole_core.errors import AnymoleError
from anymole_core.video.adaptation.icadapt import ICAdaptSettings
from anymole_core.video.adaptation.lean_adamw import BLOCK, LeanAdamW, LeanSettings, Store, round_bf16, round_f8


def test_stochastic_rounding_is_unbiased_and_picks_neighbours():
    g = torch.Generator().manual_seed(0)
    x = torch.full((200_000,), 1.0 + 2 ** -10)  # 1/4 of the way between two bf16 values
    r = round_bf16(x, g).float()
    assert set(r.unique().tolist()) == {1.0, 1.0 + 2 ** -7}
    assert abs(r.mean().item() - x[0].item()) < 2e-5
    y = torch.full((200_000,), -3.3)
    q = round_f8(y, g).float()
    assert set(q.unique().tolist()) == {-3.25, -3.5}  # the e4m3 neighbours of -3.3
    assert abs(q.mean().item() + 3.3) < 2e-3
    exact = torch.tensor([0.0, 448.0, -2.0, 0.001953125])
    assert torch.equal(round_f8(exact, g).float(), exact)


def test_stochastic_rounding_keeps_small_ema_increments():
    """v <- 0.999 v + 0.001 g^2 stored in bf16: round-to-nearest freezes v, stochastic rounding follows it."""
    g = torch.Generator().manual_seed(1)
    v_sr = torch.full((4096,), 1.0, dtype=torch.bfloat16)
    v_rn = v_sr.clone()
    for _ in range(3000):
        v_sr = round_bf16(v_sr.float() * 0.999 + 0.001 * 0.25, g)
        v_rn = (v_rn.float() * 0.999 + 0.001 * 0.25).to(torch.bfloat16)
    exact = 0.25 + 0.75 * 0.999 ** 3000
    assert v_rn.float().mean().item() == 1.0                      # stuck
    assert abs(v_sr.float().mean().item() - exact) < 0.01 * exact  # tracks the decay


@pytest.mark.parametrize("sqrt", [False, True])
def test_8bit_store_round_trip(sqrt):
    g = torch.Generator().manual_seed(2)
    n = 3 * BLOCK + 17
    x = torch.randn(n, generator=g).abs() * torch.logspace(-3, 0, n) if sqrt else torch.randn(n, generator=g)
    s = Store(n, "8bit", torch.device("cpu"), sqrt=sqrt)
    s.put(0, n, x, g)
    back = s.get(0, n)
    rel = ((back - x).abs() / x.abs().clamp_min(1e-12)).median().item()
    assert rel < 0.1
    assert s.nbytes == 4 * BLOCK + 4 * 4


def _layers(seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(7, 33), nn.GELU(), nn.Linear(33, 5))


def _run(opt_kind, accum, clip, steps=5, moments="fp32", store="fp32"):
    net = _layers()
    params = list(net.parameters())
    g = torch.Generator().manual_seed(5)
    data = [(torch.randn(4, 7, generator=g), torch.randn(4, 5, generator=g)) for _ in range(steps * accum)]
    losses = []
    if opt_kind == "torch":
        opt = torch.optim.AdamW(params, lr=1e-2)
        for s in range(steps):
            opt.zero_grad(set_to_none=True)
            tot = 0.0
            for k in range(accum):
                x, y = data[s * accum + k]
                loss = ((net(x) - y) ** 2).mean() / accum
                loss.backward()
                tot += loss.item()
            if clip:
                torch.nn.utils.clip_grad_norm_(params, clip)
            opt.step()
            losses.append(tot)
        return net, losses
    opt = LeanAdamW(params, LeanSettings(lr=1e-2, max_grad_norm=clip, moments=moments, grad_store=store))
    with opt.attached():
        for s in range(steps):
            tot = 0.0
            for k in range(accum):
                opt.micro_batch(k, accum)
                x, y = data[s * accum + k]
                loss = ((net(x) - y) ** 2).mean() / accum
                loss.backward()
                assert all(p.grad is None for p in params)  # no gradient left in p.grad
                tot += loss.item()
            opt.step()
            losses.append(tot)
    return net, losses


@pytest.mark.parametrize("accum,clip", [(1, 0.0), (1, 0.05), (3, 0.0), (3, 0.05)])
def test_fp32_state_equals_torch_adamw_bit_for_bit(accum, clip):
    ref, l_ref = _run("torch", accum, clip)
    lean, l_lean = _run("lean", accum, clip)
    assert l_lean == l_ref
    for a, b in zip(ref.parameters(), lean.parameters()):
        assert torch.equal(a, b)


def test_lean_refuses_half_precision_parameters():
    p = nn.Parameter(torch.zeros(3, dtype=torch.bfloat16))
    with pytest.raises(TypeError):
        LeanAdamW([p])
    with pytest.raises(AnymoleError):
        ICAdaptSettings(memory="tiny")


@pytest.fixture(scope="module")
def icadapt_runs():
    """Five ICAdapt steps on the tiny model (accumulation 2, the global clip active) per memory mode."""
    from benchmarks.lean_adamw_curve import mode_runs

    return mode_runs(5, 1e-3, views=1, frames=18, intervals=(1,))


def _update_difference(base, ref, other):
    num = sum(((other[k] - ref[k]) ** 2).sum() for k in ref) ** 0.5
    den = sum(((ref[k] - base[k]) ** 2).sum() for k in ref) ** 0.5
    return float(num / den)


# measured (5 steps, lr 1e-3): loss curve max relative difference 0 / 5.7e-5 / 1.6e-4, relative
# difference of the total update 0 / 8e-3 / 4e-2 for lean-fp32 / lean-bf16 / lean-8bit
@pytest.mark.parametrize("mode,loss_rtol,update_rtol", [("lean-fp32", 0.0, 0.0), ("lean-bf16", 1e-3, 0.03),
                                                         ("lean-8bit", 2e-3, 0.12)])
def test_icadapt_lean_modes_follow_standard_adamw(icadapt_runs, mode, loss_rtol, update_rtol):
    base, out = icadapt_runs
    d_ref, l_ref = out["standard"]
    d, losses = out[mode]
    assert len(losses) == len(l_ref) == 5
    assert max(abs(a - b) / abs(b) for a, b in zip(losses, l_ref)) <= loss_rtol
    assert _update_difference(base, d_ref, d) <= update_rtol
    assert _update_difference(base, d_ref, {k: base[k] for k in d_ref}) == 1.0  # the update is not zero


def test_node_offers_every_memory_mode():
    from anymole_core.video.adaptation.icadapt import MEMORY_MODES
    from nodes.video import ICAdaptFinetune

    assert tuple(ICAdaptFinetune.INPUT_TYPES()["required"]["memory"][0]) == tuple(MEMORY_MODES)
