"""The matmul precision setting: what each value resolves to, that the bf16 context rounds every GEMM
form of a training step and restores the previous setting, and that fp32 is exact where it applies."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from combou_core import precision
from combou_core.errors import CombouError
from combou_core.nets import CriticEnsemble

# The rounding is AMX's: with AVX512_BF16 alone (AMD EPYC family 26, torch 2.13.0) the setting routes
# float32 GEMMs to oneDNN's kernels, which keep fp32 products (relative error ~3e-7) at ~2.2x MKL's rate.
AMX = precision.amx_supported()
needs_amx = pytest.mark.skipif(not AMX, reason="this CPU has no AMX: its products are not rounded to bf16")


def _products(seed: int = 0) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Each GEMM form the step uses, as (float32 result, float64 reference)."""
    g = torch.Generator().manual_seed(seed)
    x, w, b = (torch.randn(512, 256, generator=g), torch.randn(256, 256, generator=g),
               torch.randn(256, generator=g))
    xb, wb, bb = (torch.randn(2, 512, 256, generator=g), torch.randn(2, 256, 256, generator=g),
                  torch.randn(2, 1, 256, generator=g))
    d = {k: v.double() for k, v in dict(x=x, w=w, b=b, xb=xb, wb=wb, bb=bb).items()}
    acc = torch.zeros(2, 256, 256)
    return {
        "mm": (torch.mm(x, w), d["x"] @ d["w"]),
        "linear (addmm)": (F.linear(x, w.t(), b), d["x"] @ d["w"] + d["b"]),
        "bmm": (torch.bmm(xb, wb), d["xb"] @ d["wb"]),
        "bmm out=": (torch.bmm(xb, wb, out=torch.empty(2, 512, 256)), d["xb"] @ d["wb"]),
        "baddbmm": (torch.baddbmm(bb, xb, wb), d["bb"] + d["xb"] @ d["wb"]),
        "baddbmm_ (transposed, in place)": (acc.baddbmm_(xb.transpose(1, 2), xb),
                                            d["xb"].transpose(1, 2) @ d["xb"]),
    }


def _rel(a: torch.Tensor, ref: torch.Tensor) -> float:
    return float((a.double() - ref).norm() / ref.norm())


@needs_amx
def test_bf16_rounds_every_gemm_form_and_restores_the_setting():
    before = torch.backends.mkldnn.matmul.fp32_precision
    exact = {k: v[0] for k, v in _products().items()}
    with precision.matmul_precision("bf16") as p:
        assert p == "bf16" and precision.current() == "bf16"
        rounded = _products()
    assert torch.backends.mkldnn.matmul.fp32_precision == before and precision.current() == "highest"
    for name, (out, ref) in rounded.items():
        # bf16 keeps 8 significant bits: a 256-term product's relative error is ~2e-3 (fp32: ~3e-7)
        assert 5e-4 < _rel(out, ref) < 1e-2, (name, _rel(out, ref))
        assert _rel(exact[name], ref) < 1e-5, name
        assert out.dtype == torch.float32  # the tensors stay float32; only the products' inputs are rounded
    after = _products()
    for name in exact:  # back to fp32: the same products, bit for bit
        assert torch.equal(after[name][0], exact[name]), name


@needs_amx
def test_the_hand_written_critic_runs_in_bf16_under_the_context():
    torch.manual_seed(0)
    critic = CriticEnsemble(11, 3, (256, 256), ensemble=2)
    obs, act = torch.randn(2048, 11), torch.randn(2048, 3)
    with torch.no_grad():
        q32 = critic(obs, act)
        q64 = CriticEnsemble(11, 3, (256, 256), ensemble=2).double()
        q64.load_state_dict(critic.state_dict())
        ref = q64(obs.double(), act.double())
        with precision.matmul_precision("bf16"):
            q16 = critic(obs, act)
    assert _rel(q32, ref) < 1e-5
    assert 1e-4 < _rel(q16, ref) < 2e-2


def test_the_setting_is_restored_after_an_exception():
    before = torch.backends.mkldnn.matmul.fp32_precision
    with pytest.raises(RuntimeError, match="inside"):
        with precision.matmul_precision("bf16"):
            raise RuntimeError("inside")
    assert torch.backends.mkldnn.matmul.fp32_precision == before


def test_nested_contexts_restore_in_order():
    with precision.matmul_precision("bf16"):
        with precision.matmul_precision("highest"):
            assert precision.current() == "highest"
        assert precision.current() == "bf16"
    assert precision.current() == "highest"


def test_without_bf16_kernels_every_setting_resolves_to_fp32_and_products_are_exact(monkeypatch):
    monkeypatch.setattr(precision, "bf16_kernels", lambda: False)
    monkeypatch.setattr(precision, "BF16_PARITY", {"train_combo": "measured"})
    for setting in precision.MATMUL_PRECISIONS:
        assert precision.resolve(setting, "train_combo") == "highest"
    exact = {k: v[0] for k, v in _products().items()}
    with precision.matmul_precision(precision.resolve("bf16", "train_combo")):
        same = _products()
    for name in exact:
        assert torch.equal(same[name][0], exact[name]), name


def test_auto_gives_bf16_only_to_parts_with_shown_parity(monkeypatch):
    monkeypatch.setattr(precision, "bf16_kernels", lambda: True)
    monkeypatch.setattr(precision, "BF16_PARITY", {"train_combo": "measured"})
    assert precision.resolve("auto", "train_combo") == "bf16"
    assert precision.resolve("auto", "online_sac") == "highest"
    assert precision.resolve("bf16", "online_sac") == "bf16"  # asked for explicitly
    assert precision.resolve("highest", "train_combo") == "highest"
    assert precision.resolve("auto", "train_combo", "cuda") == "highest"  # a oneDNN (CPU) setting


def test_auto_is_in_no_key_and_an_explicit_precision_is_in_every_training_key():
    assert precision.key_entry("auto") == {}
    assert precision.key_entry("bf16") == {"matmul_precision": "bf16"}
    assert precision.key_entry("highest") == {"matmul_precision": "highest"}


def test_bf16_kernels_are_amx_or_avx512_bf16(monkeypatch):
    """oneDNN's bf16 GEMMs run on AMX tiles or on AVX512_BF16: either makes `auto` give bf16."""
    for amx, avx in ((False, False), (True, False), (False, True)):
        monkeypatch.setattr(precision, "amx_supported", lambda amx=amx: amx)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda avx=avx: avx)
        assert precision.bf16_kernels() == (amx or avx)
        assert precision.resolve("auto", "train_combo") == ("bf16" if amx or avx else "highest")


@pytest.mark.parametrize("bad", ["fp16", "medium", "", None, 1])
def test_bad_settings_are_rejected_naming_the_choices(bad):
    with pytest.raises(CombouError, match=r"must be one of \['highest', 'bf16', 'auto'\]"):
        precision.resolve(bad, "train_combo")
    with pytest.raises(CombouError, match="matmul precision"):
        with precision.matmul_precision("auto"):  # the context takes a resolved value only
            pass


@needs_amx
def test_evaluation_acts_in_fp32_inside_a_bf16_block():
    from combou_core.evaluation import evaluate
    from combou_core.nets import TanhGaussianActor

    torch.manual_seed(0)
    actor = TanhGaussianActor(11, 3, (256, 256), (-1.0,) * 3, (1.0,) * 3)  # Hopper: returns move with actions
    plain = evaluate(actor, "Hopper-v5", 2, seed=0)
    with precision.matmul_precision("bf16"):
        inside = evaluate(actor, "Hopper-v5", 2, seed=0)
        assert precision.current() == "bf16"
        with precision.matmul_precision("bf16"), torch.no_grad():  # what the policy would act on in bf16
            o = torch.randn(64, 11)
            assert not torch.equal(actor.act(o), _fp32(lambda: actor.act(o)))
    assert inside == plain


def _fp32(fn):
    with precision.matmul_precision("highest"):
        return fn()


def test_the_cpu_model_names_the_family_and_model_of_the_first_processor():
    # Two processors of a 2-core VM whose hypervisor shows only "AMD EPYC" as the name.
    cpuinfo = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
               "model name\t: AMD EPYC\nflags\t\t: fpu avx2\n\n"
               "processor\t: 1\ncpu family\t: 23\nmodel\t\t: 49\nmodel name\t: Other\n")
    assert precision.cpu_model(cpuinfo) == "AMD EPYC (family 25, model 1)"
    # Without the numbers (not x86) the name alone; with no name at all, the platform's word.
    assert precision.cpu_model("processor\t: 0\nmodel name\t: Some ARM core\n") == "Some ARM core"
    assert precision.cpu_model("") != ""


def test_the_manifest_word_for_products_follows_what_the_cpu_did():
    """`products` says "bf16" only where the bf16 setting measurably rounds a product on this CPU (AMX),
    "fp32" where it is oneDNN's fp32 kernel (AVX512_BF16 alone) or fp32 was asked for."""
    with precision.matmul_precision("bf16"):
        out, ref = _products()["mm"]
    rounded = _rel(out, ref) > 1e-4
    assert precision.bf16_rounds_products() == rounded
    assert precision.products("bf16") == ("bf16" if rounded else "fp32")
    assert precision.products("highest") == "fp32"
