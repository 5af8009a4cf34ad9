"""networks.py + weights.py: FoundationPose layout, golden outputs (strict load), checkpoint variants."""

from __future__ import annotations

import importlib.util
import json
import math

import pytest
import torch

from bop_oneviewall.networks import RefineNet, ScoreNet, layout, sinusoidal_table
from bop_oneviewall.weights import (
    FOUNDATIONPOSE_FOLDERS,
    extract_state_dict,
    load_network,
    resolve_checkpoint,
    save_checkpoint,
)
from bop_oneviewall.errors import BopInputError

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def fixture_dir(shared_dir):
    d = shared_dir / "fixtures" / "foundationpose_format"
    if not (d / "manifest.json").exists():
        pytest.skip(f"needs {d} (FoundationPose-format fixture in ../shared)")
    return d


@pytest.fixture(scope="module")
def manifest(fixture_dir):
    return json.loads((fixture_dir / "manifest.json").read_text())


@pytest.fixture(scope="module")
def make_weights(fixture_dir):
    spec = importlib.util.spec_from_file_location("fp_make_weights", fixture_dir / "make_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make_weights


def _standin(manifest, make_weights, kind):
    sd = make_weights(manifest[kind]["manifest"], manifest[kind]["seed"])
    return {k: v for k, v in sd.items() if v is not None}  # '.pe' left to the module


# ---------------------------------------------------------------- fixture (needs ../shared)


@pytest.mark.shared
@pytest.mark.parametrize("kind,cls", [("refine", RefineNet), ("score", ScoreNet)])
def test_layout_matches_manifest(manifest, kind, cls):
    net = cls()
    want = [(k, s, d) for k, s, d in manifest[kind]["manifest"]]
    assert layout(net) == want
    # n_params in the manifest counts every float entry but the positional table
    n = sum(v.numel() for k, v in net.state_dict().items() if v.is_floating_point() and not k.endswith(".pe"))
    assert n == manifest[kind]["n_params"]
    assert float(net.pos_embed.pe.double().sum()) == pytest.approx(
        manifest[kind]["param_sums"]["pos_embed.pe"], rel=1e-9
    )


#: torch.randn's values depend on the CPU's kernel path (vectorised Box-Muller: AVX2, AVX-512, NEON or
#: scalar log / cos), each within a few float32 ulps; a checksum of n such values then moves by up to
#: about that many ulps of sum |v| (the sums of zero-mean weights cancel: a relative tolerance on the
#: sum itself would not hold). Measured, torch's default kernels against the manifest: 2.7e-5 on a sum of
#: -10.78, at most 1.8 ulps of sum |v| over all entries (0 on this AVX2 machine).
CHECKSUM_ULPS = 8


@pytest.mark.shared
@pytest.mark.float_sensitive
def test_standin_weights_sums(manifest, make_weights):
    # our generation of the stand-in weights matches the manifest's checksums, within float32 rounding
    for kind in ("refine", "score"):
        sd = _standin(manifest, make_weights, kind)
        for k, v in sd.items():
            bound = CHECKSUM_ULPS * 2.0**-24 * float(v.double().abs().sum()) + 1e-9
            assert float(v.double().sum()) == pytest.approx(manifest[kind]["param_sums"][k], rel=0, abs=bound), k


@pytest.mark.slow
@pytest.mark.shared
def test_refine_golden_outputs(fixture_dir, manifest, make_weights):
    net = RefineNet().eval()
    sd = _standin(manifest, make_weights, "refine")
    sd["pos_embed.pe"] = net.pos_embed.pe
    net.load_state_dict(sd, strict=True)
    io = torch.load(fixture_dir / "refine_golden_io.pt", weights_only=True)
    with torch.no_grad():
        out = net(io["A"], io["B"])
    for k in ("trans", "rot"):
        torch.testing.assert_close(out[k], io["outputs"][k], atol=1e-4, rtol=1e-4)


@pytest.mark.slow
@pytest.mark.shared
def test_score_golden_outputs(fixture_dir, manifest, make_weights):
    net = ScoreNet().eval()
    sd = _standin(manifest, make_weights, "score")
    sd["pos_embed.pe"] = net.pos_embed.pe
    net.load_state_dict(sd, strict=True)
    io = torch.load(fixture_dir / "score_golden_io.pt", weights_only=True)
    with torch.no_grad():
        out = net(io["A"], io["B"], io["L"])["score_logit"]
    want = io["outputs"]["score_logit"]
    assert out.shape == want.shape == (1, int(io["L"]))
    torch.testing.assert_close(out, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.parametrize("wrap", ["plain", "model", "module", "model+module"])
def test_real_checkpoint_variants_load(tmp_path, fixture_dir, manifest, make_weights, wrap):
    """model_best.pth as FoundationPose writes it: maybe under 'model', maybe 'module.'-prefixed."""
    sd = _standin(manifest, make_weights, "refine")
    if "module" in wrap:
        sd = {"module." + k: v for k, v in sd.items()}
    obj = {"model": sd, "epoch": 7} if "model" in wrap else sd
    run = tmp_path / FOUNDATIONPOSE_FOLDERS["refine"]
    run.mkdir()
    torch.save(obj, run / "model_best.pth")
    net = load_network("refine", tmp_path)
    assert not net.training
    io = torch.load(fixture_dir / "refine_golden_io.pt", weights_only=True)
    with torch.no_grad():
        out = net(io["A"][:2], io["B"][:2])
    torch.testing.assert_close(out["rot"], io["outputs"]["rot"][:2], atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------- self-contained (fresh machine)


def test_positional_table_formula():
    pe = sinusoidal_table(400, 512)[0].double()
    assert pe.shape == (400, 512)
    p, i = 37, 10  # pe[p, 2i] = sin(p / 10000^(2i/d)), pe[p, 2i+1] = cos(...)
    ang = p / 10000 ** (2 * i / 512)
    assert float(pe[p, 2 * i]) == pytest.approx(math.sin(ang), abs=1e-5)
    assert float(pe[p, 2 * i + 1]) == pytest.approx(math.cos(ang), abs=1e-5)
    assert torch.all(pe[0, 0::2] == 0) and torch.all(pe[0, 1::2] == 1)


@pytest.mark.slow
def test_full_layout_shapes_and_strict_roundtrip(tmp_path):
    """Without the fixture: the full-width layout has FoundationPose's checkpoint structure (one
    encoder shared by A and B, 512-wide transformer heads), and a self-generated state dict loads
    strictly through every checkpoint wrapper."""
    net = RefineNet()
    sd = net.state_dict()
    assert sd["encodeA.0.net.0.weight"].shape == (64, 6, 7, 7)
    assert sd["encodeAB.0.conv1.weight"].shape == (256, 256, 3, 3)
    assert sd["encodeAB.2.net.0.weight"].shape == (512, 256, 3, 3)
    assert sd["trans_head.0.self_attn.in_proj_weight"].shape == (1536, 512)
    assert sd["trans_head.0.linear1.weight"].shape == (512, 512)  # feed-forward 512
    assert sd["rot_head.1.weight"].shape == (3, 512)
    assert sd["pos_embed.pe"].shape == (1, 400, 512)
    assert not any(k.startswith("encodeB") for k in sd)  # one encoder shared by A and B
    s = ScoreNet().state_dict()
    assert s["att_cross.in_proj_weight"].shape == (1536, 512) and s["linear.weight"].shape == (1, 512)
    g = torch.Generator().manual_seed(0)
    rnd = {k: (torch.randn(v.shape, generator=g) * 0.05 if v.is_floating_point() else v) for k, v in sd.items()}
    for k in rnd:
        if k.endswith("running_var"):
            rnd[k] = rnd[k].abs() + 0.5
    run = tmp_path / FOUNDATIONPOSE_FOLDERS["refine"]
    run.mkdir()
    torch.save({"model": {"module." + k: v for k, v in rnd.items()}}, run / "model_best.pth")
    loaded = load_network("refine", tmp_path)
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, rnd[k]), k


def _small_inputs(n, seed=0, size=160):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 6, size, size, generator=g), torch.rand(n, 6, size, size, generator=g)


# An independent re-implementation of both networks from their state dicts alone, with plain tensor
# operations (no module's forward is called), following the FoundationPose architecture: encoder
# (7x7/2 and 3x3/2 conv-BN-ReLU, two residual blocks) shared by A and B, pair encoder on the
# channel concatenation, tokens + sinusoidal positions, post-norm transformer layers / attention.


def _f_conv_bn_relu(x, sd, pre, stride):
    w = sd[pre + "net.0.weight"]
    x = torch.nn.functional.conv2d(x, w, sd[pre + "net.0.bias"], stride, (w.shape[-1] - 1) // 2)
    return torch.relu(_f_bn(x, sd, pre + "net.1."))


def _f_bn(x, sd, pre):
    scale = sd[pre + "weight"] / torch.sqrt(sd[pre + "running_var"] + 1e-5)
    shift = sd[pre + "bias"] - sd[pre + "running_mean"] * scale
    return x * scale[:, None, None] + shift[:, None, None]


def _f_block(x, sd, pre):
    y = torch.nn.functional.conv2d(x, sd[pre + "conv1.weight"], sd[pre + "conv1.bias"], 1, 1)
    y = torch.relu(_f_bn(y, sd, pre + "bn1."))
    y = _f_bn(torch.nn.functional.conv2d(y, sd[pre + "conv2.weight"], sd[pre + "conv2.bias"], 1, 1), sd, pre + "bn2.")
    return torch.relu(y + x)


def _f_attention(q_in, kv_in, sd, pre, heads=4):
    """Multi-head attention: softmax(Q K^T / sqrt(d_h)) V per head, then the output projection."""
    d = q_in.shape[-1]
    W, b = sd[pre + "in_proj_weight"], sd[pre + "in_proj_bias"]
    q = q_in @ W[:d].T + b[:d]
    k = kv_in @ W[d : 2 * d].T + b[d : 2 * d]
    v = kv_in @ W[2 * d :].T + b[2 * d :]
    split = lambda x: x.reshape(*x.shape[:-1], heads, d // heads).transpose(-2, -3)  # (B, h, T, dh)
    att = torch.softmax(split(q) @ split(k).transpose(-1, -2) / math.sqrt(d // heads), dim=-1)
    o = (att @ split(v)).transpose(-2, -3).reshape(q_in.shape)
    return o @ sd[pre + "out_proj.weight"].T + sd[pre + "out_proj.bias"]


def _f_layer_norm(x, sd, pre):
    return torch.nn.functional.layer_norm(x, x.shape[-1:], sd[pre + "weight"], sd[pre + "bias"], 1e-5)


def _f_encoder_layer(x, sd, pre):
    """Post-norm transformer layer (PyTorch's default): x = LN1(x + SA(x)); x = LN2(x + FF(x))."""
    x = _f_layer_norm(x + _f_attention(x, x, sd, pre + "self_attn."), sd, pre + "norm1.")
    ff = torch.relu(x @ sd[pre + "linear1.weight"].T + sd[pre + "linear1.bias"])
    ff = ff @ sd[pre + "linear2.weight"].T + sd[pre + "linear2.bias"]
    return _f_layer_norm(x + ff, sd, pre + "norm2.")


def _f_tokens(A, B, sd, single, pair):
    x = torch.cat([A, B])
    x = _f_conv_bn_relu(x, sd, f"{single}.0.", 2)
    x = _f_conv_bn_relu(x, sd, f"{single}.1.", 2)
    x = _f_block(_f_block(x, sd, f"{single}.2."), sd, f"{single}.3.")
    n = A.shape[0]
    x = torch.cat([x[:n], x[n:]], 1)
    x = _f_block(_f_block(x, sd, f"{pair}.0."), sd, f"{pair}.1.")
    x = _f_conv_bn_relu(x, sd, f"{pair}.2.", 2)
    x = _f_block(_f_block(x, sd, f"{pair}.3."), sd, f"{pair}.4.")
    tok = x.flatten(2).transpose(1, 2)
    return tok + sinusoidal_table(tok.shape[1], tok.shape[2])


def _f_refine(A, B, sd):
    tok = _f_tokens(A, B, sd, "encodeA", "encodeAB")
    out = {}
    for head, key in (("trans_head", "trans"), ("rot_head", "rot")):
        y = _f_encoder_layer(tok, sd, f"{head}.0.").mean(1)
        out[key] = y @ sd[f"{head}.1.weight"].T + sd[f"{head}.1.bias"]
    return out


def _f_score(A, B, L, sd):
    tok = _f_tokens(A, B, sd, "encoderA", "encoderAB")
    feat = _f_attention(tok, tok, sd, "att.").mean(1).reshape(-1, L, tok.shape[-1])
    x = _f_attention(feat, feat, sd, "att_cross.")
    return (x @ sd["linear.weight"].T + sd["linear.bias"]).reshape(-1, L)


def _randomised(net, seed):
    """The net with random weights and BatchNorm statistics (not the zero-init heads), eval mode."""
    g = torch.Generator().manual_seed(seed)
    sd = {
        k: (torch.randn(v.shape, generator=g) * 0.2 if v.is_floating_point() and not k.endswith(".pe") else v)
        for k, v in net.state_dict().items()
    }
    for k in sd:
        if k.endswith("running_var"):
            sd[k] = sd[k].abs() + 0.5
    net.load_state_dict(sd)
    return net.eval(), sd


def test_refine_net_equals_an_independent_reimplementation():
    """RefineNet's forward equals the functional re-implementation above, and a batch gives the
    same outputs as its items one by one (no mixing across the batch in eval mode)."""
    net, sd = _randomised(RefineNet(width=0.125), 0)
    A, B = _small_inputs(3, size=32)
    with torch.no_grad():
        full = net(A, B)
        one = net(A[1:2], B[1:2])
        ref = _f_refine(A, B, sd)
    for k in ("trans", "rot"):
        torch.testing.assert_close(full[k], ref[k], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(full[k][1:2], one[k], atol=1e-5, rtol=1e-5)
    assert float(ref["trans"].abs().max()) > 1e-2  # the comparison is not of two zero vectors
    assert not torch.allclose(full["trans"], full["rot"])


def test_score_net_equals_an_independent_reimplementation():
    net, sd = _randomised(ScoreNet(width=0.125), 1)
    A, B = _small_inputs(6, seed=2, size=32)
    with torch.no_grad():
        got = net(A, B, 3)["score_logit"]
        ref = _f_score(A, B, 3, sd)
    assert got.shape == (2, 3)
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
    assert float(ref.std()) > 1e-3


def test_score_groups_are_independent_and_permutation_equivariant():
    torch.manual_seed(1)
    net = ScoreNet(width=0.125).eval()
    A, B = _small_inputs(6, seed=3)
    with torch.no_grad():
        two_groups = net(A, B, 3)["score_logit"]
        g0 = net(A[:3], B[:3], 3)["score_logit"]
        perm = torch.tensor([2, 0, 1])
        g0p = net(A[:3][perm], B[:3][perm], 3)["score_logit"]
        grouped = net(A[:3], B[:3], 1)["score_logit"]
    assert two_groups.shape == (2, 3)
    torch.testing.assert_close(two_groups[0:1], g0, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(g0p[0], g0[0][perm], atol=1e-5, rtol=1e-5)  # equivariant, no position in the group
    assert grouped.shape == (3, 1) and not torch.allclose(grouped[:, 0], g0[0])  # the cross attention matters


def test_bad_inputs_raise():
    net = RefineNet(width=0.125).eval()
    with pytest.raises(ValueError):
        net(torch.zeros(1, 4, 160, 160), torch.zeros(1, 4, 160, 160))
    with pytest.raises(ValueError):
        ScoreNet(width=0.125)(torch.zeros(5, 6, 32, 32), torch.zeros(5, 6, 32, 32), 2)


def test_missing_weights_message(tmp_path, monkeypatch):
    monkeypatch.delenv("BOP_ONEVIEWALL_WEIGHTS", raising=False)
    with pytest.raises(BopInputError, match="FoundationPose"):
        resolve_checkpoint("refine", None)
    with pytest.raises(BopInputError, match=r"2024-01-11-20-02-45/model_best.pth"):
        resolve_checkpoint("score", tmp_path)
    with pytest.raises(BopInputError, match="does not exist"):
        resolve_checkpoint("score", tmp_path / "nope")


def test_layout_mismatch_is_a_clear_error(tmp_path):
    run = tmp_path / FOUNDATIONPOSE_FOLDERS["score"]
    run.mkdir()
    sd = ScoreNet().state_dict()
    sd.pop("linear.bias")
    torch.save(sd, run / "model_best.pth")
    with pytest.raises(BopInputError, match="linear.bias"):
        load_network("score", tmp_path)


def test_small_width_checkpoint_roundtrip(tmp_path):
    torch.manual_seed(2)
    net = ScoreNet(width=0.125)
    save_checkpoint(tmp_path / "oneviewall-score-w0.125" / "model_best.pth", net, "score", step=3)
    back = load_network("score", tmp_path)
    assert back.width == 0.125
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k])
    assert (
        extract_state_dict(
            torch.load(tmp_path / "oneviewall-score-w0.125" / "model_best.pth", weights_only=True)
        ).keys()
        == net.state_dict().keys()
    )
    with pytest.raises(BopInputError, match="missing the refine checkpoint"):
        load_network("refine", tmp_path)


def test_small_variant_crop_size_is_stored_and_used(tmp_path):
    torch.manual_seed(4)
    net = RefineNet(width=0.125)
    net.crop_size = 80
    save_checkpoint(tmp_path / "oneviewall-refine-w0.125" / "model_best.pth", net, "refine")
    back = load_network("refine", tmp_path)
    assert back.crop_size == 80
    from bop_oneviewall.refine.learned import LearnedRefiner

    seen = []
    back.register_forward_pre_hook(lambda m, inp: seen.append(tuple(inp[0].shape)))
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(300, 3, generator=g) * 30
    K = torch.tensor([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    depth = torch.full((120, 160), 600.0)
    from bop_oneviewall.crops import query_xyz_map

    LearnedRefiner(back, iterations=1).refine_arrays(
        points_obj=pts,
        colors=torch.rand(300, 3, generator=g),
        rgb=torch.zeros(120, 160, 3, dtype=torch.uint8),
        xyz_map=query_xyz_map(depth, K),
        K=K,
        diameter_mm=100.0,
        R=torch.eye(3)[None],
        t=torch.tensor([[0, 0, 600.0]]),
    )
    assert seen == [(1, 6, 80, 80)]


def test_run_config_crop_ratio_is_used(tmp_path):
    """FoundationPose keeps config.yml next to model_best.pth; its crop_ratio drives the crops."""
    from bop_oneviewall.refine.learned import LearnedRefiner
    from bop_oneviewall.score.learned import LearnedScorer

    run = tmp_path / FOUNDATIONPOSE_FOLDERS["score"]
    run.mkdir()
    torch.save({"model": ScoreNet(width=0.125).state_dict(), "width": 0.125}, run / "model_best.pth")
    net = load_network("score", run / "model_best.pth")
    assert not hasattr(net, "crop_ratio") and LearnedScorer(net).crop_ratio == 1.2  # default without config
    (run / "config.yml").write_text("crop_ratio: 1.1\nc_in: 6\n")
    net = load_network("score", tmp_path)
    assert net.crop_ratio == pytest.approx(1.1)
    assert LearnedScorer(net).crop_ratio == pytest.approx(1.1)
    assert LearnedScorer(net, crop_ratio=1.3).crop_ratio == pytest.approx(1.3)  # explicit wins
    assert LearnedRefiner(RefineNet(width=0.125)).crop_ratio == 1.2
