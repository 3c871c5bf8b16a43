"""Module-by-module parity of the Flax building blocks against small torch re-statements written in this file.

Every torch module here is written from the documented semantics (tests/fixtures/OFFICIAL_README.md), not copied from
the official code; weights go torch -> flax through ``ttsa3r_convert.key_table`` (``classify`` + ``to_flax``), so the
layout rules are exercised too. Errors are max abs and max abs / max |torch| (never means), all in float32.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsa3r_convert import key_table
from ttsa3r_jax.model import dpt_head, layers, linear_head, postprocess

jax.config.update("jax_default_matmul_precision", "highest")

torch = pytest.importorskip("torch")
F = torch.nn.functional
tnn = torch.nn

BASE = 100.0  # RoPE100
REL_BAR = 1e-6  # single module: max abs err / max |torch|
MEASURED: dict[str, tuple[float, float]] = {}


# --------------------------------------------------------------------------------------------- helpers
def errors(ours, ref) -> tuple[float, float]:
    """(max abs error, max abs error / max |ref|) in float64."""
    ours = np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"shape {ours.shape} != torch {ref.shape}"
    assert np.isfinite(ours).all() and np.isfinite(ref).all(), "non-finite values"
    err = float(np.abs(ours - ref).max())
    return err, err / max(float(np.abs(ref).max()), 1e-30)


def check(ours, ref, what: str, rel_bar: float = REL_BAR, abs_bar: float | None = None) -> tuple[float, float]:
    """Assert max rel (and optionally max abs) error below the bars; record and print the measurement."""
    err, rel = errors(ours, ref)
    MEASURED[what] = (err, rel)
    print(f"[parity] {what}: max abs {err:.3g}, max rel {rel:.3g}")
    assert rel <= rel_bar, f"{what}: max abs {err:.3g}, max abs / max |torch| {rel:.3g} > {rel_bar:g}"
    if abs_bar is not None:
        assert err <= abs_bar, f"{what}: max abs {err:.3g} > {abs_bar:g}"
    return err, rel


def check_differs(ours, ref, what: str, min_rel: float) -> float:
    """Assert a known-wrong variant is far from the reference (so the parity check above can fail)."""
    err, rel = errors(ours, ref)
    print(f"[differs] {what}: max abs {err:.3g}, max rel {rel:.3g}")
    assert rel > min_rel, f"{what}: expected max rel > {min_rel:g}, measured max abs {err:.3g}, max rel {rel:.3g}"
    return rel


def t2n(t) -> np.ndarray:
    return t.detach().cpu().numpy()


def randomize(module, seed: int):
    """Random float32 weights with O(1) activations; LayerNorm affine params far from (1, 0) so swaps show."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (tnn.Linear, tnn.Conv2d, tnn.ConvTranspose2d)):
                if isinstance(m, tnn.Linear):
                    fan_in = m.in_features
                elif isinstance(m, tnn.ConvTranspose2d):
                    fan_in = m.in_channels  # stride == kernel: one tap per output pixel
                else:
                    fan_in = m.in_channels * m.kernel_size[0] * m.kernel_size[1]
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) / fan_in**0.5)
                if m.bias is not None:
                    m.bias.copy_(0.2 * torch.randn(m.bias.shape, generator=g))
            elif isinstance(m, tnn.LayerNorm):
                m.weight.copy_(1.0 + 0.3 * torch.randn(m.weight.shape, generator=g))
                m.bias.copy_(0.3 * torch.randn(m.bias.shape, generator=g))
    return module.eval()


def flax_params(module) -> dict:
    """torch state_dict -> flax variables via the converter's key table (a dummy ``m.`` prefix anchors patterns)."""
    tree: dict = {}
    for key, value in module.state_dict().items():
        path, kind = key_table.classify("m." + key)
        node = tree
        for part in path[1:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = jnp.asarray(key_table.to_flax(kind, t2n(value)))
    return {"params": tree}


def assert_same_tree(params, module: nn.Module, *args):
    """The converted tree has exactly the parameter names and shapes that ``module.init`` creates."""
    want = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *args))
    shapes = lambda t: {
        "/".join(str(getattr(k, "key", k)) for k in p): tuple(v.shape)
        for p, v in jax.tree_util.tree_flatten_with_path(t)[0]
    }
    got, exp = shapes(params), shapes(want)
    assert got == exp, f"converted params differ from init: missing {set(exp) - set(got)}, extra {set(got) - set(exp)}"


def random_positions(rng, n: int, lo: int = -3, hi: int = 20, pose_first: bool = True) -> np.ndarray:
    pos = rng.integers(lo, hi + 1, size=(n, 2)).astype(np.int32)
    if pose_first:
        pos[0] = (-1, -1)
    return pos


# --------------------------------------------------------------------------------------------- torch reference
def torch_rope(x, pos, base: float = BASE):
    """curope layout on ``x (B, H, N, Dh)`` with ``pos (B, N, 2)`` = (y, x), float32 arithmetic, cast back.

    Written per channel: channel ch uses axis ch // (Dh/2) and frequency index ch % (Dh/4); its partner is ch +- Dh/4
    inside the same half ("rotate half" form), angle = pos / base**(d / (Dh/4)).
    """
    dh = x.shape[-1]
    q = dh // 4
    ch = torch.arange(dh)
    freq_idx = (ch % q).to(torch.float32)
    axis = ch // (2 * q)
    first = (ch % (2 * q)) < q
    partner = torch.where(first, ch + q, ch - q)
    sign = torch.where(first, -1.0, 1.0)
    denom = torch.tensor(base, dtype=torch.float32) ** (freq_idx / q)  # (Dh,)
    angle = pos.to(torch.float32)[:, None, :, :][..., axis] / denom  # (B, 1, N, Dh)
    xf = x.to(torch.float32)
    out = xf * torch.cos(angle) + sign * xf[..., partner] * torch.sin(angle)
    return out.to(x.dtype)


class TMlp(tnn.Module):
    def __init__(self, dim, hidden, out):
        super().__init__()
        self.fc1, self.fc2 = tnn.Linear(dim, hidden), tnn.Linear(hidden, out)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class TSelfAttn(tnn.Module):
    def __init__(self, dim, heads, base=BASE, fp16=False):
        super().__init__()
        self.heads, self.base, self.fp16 = heads, base, fp16
        self.qkv, self.proj = tnn.Linear(dim, 3 * dim), tnn.Linear(dim, dim)

    def forward(self, x, pos):
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, H, N, Dh)
        if self.base is not None:
            if self.fp16:
                q, k = q.half(), k.half()
            q, k = torch_rope(q, pos, self.base), torch_rope(k, pos, self.base)
            q, k = q.float(), k.float()
        logits = (q @ k.transpose(-2, -1)) * (c // self.heads) ** -0.5
        out = (logits.softmax(dim=-1) @ v).transpose(1, 2).reshape(b, n, c)
        return self.proj(out)


class TCrossAttn(tnn.Module):
    def __init__(self, dim, heads, base=BASE):
        super().__init__()
        self.heads, self.base = heads, base
        self.projq, self.projk = tnn.Linear(dim, dim), tnn.Linear(dim, dim)
        self.projv, self.proj = tnn.Linear(dim, dim), tnn.Linear(dim, dim)

    def forward(self, x, y, xpos, ypos):
        b, nq, c = x.shape
        nk, h = y.shape[1], self.heads
        q = self.projq(x).reshape(b, nq, h, c // h).transpose(1, 2)
        k = self.projk(y).reshape(b, nk, h, c // h).transpose(1, 2)
        v = self.projv(y).reshape(b, nk, h, c // h).transpose(1, 2)
        if self.base is not None:
            q, k = torch_rope(q, xpos, self.base), torch_rope(k, ypos, self.base)
        logits = (q @ k.transpose(-2, -1)) * (c // h) ** -0.5  # (B, H, Nq, Nk)
        out = (logits.softmax(dim=-1) @ v).transpose(1, 2).reshape(b, nq, c)
        return self.proj(out), logits


class TEncoderBlock(tnn.Module):
    def __init__(self, dim, heads, fp16=False):
        super().__init__()
        self.norm1, self.norm2 = tnn.LayerNorm(dim, eps=1e-6), tnn.LayerNorm(dim, eps=1e-6)
        self.attn = TSelfAttn(dim, heads, fp16=fp16)
        self.mlp = TMlp(dim, 4 * dim, dim)

    def forward(self, x, pos):
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class TDecoderBlock(tnn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.norm1, self.norm2, self.norm3, self.norm_y = (tnn.LayerNorm(dim, eps=1e-6) for _ in range(4))
        self.attn, self.cross_attn = TSelfAttn(dim, heads), TCrossAttn(dim, heads)
        self.mlp = TMlp(dim, 4 * dim, dim)

    def forward(self, x, y, xpos, ypos):
        x = x + self.attn(self.norm1(x), xpos)
        ca, logits = self.cross_attn(self.norm2(x), self.norm_y(y), xpos, ypos)
        x = x + ca
        return x + self.mlp(self.norm3(x)), logits


class TModLN(tnn.Module):
    def __init__(self, dim):
        super().__init__()
        self.norm = tnn.LayerNorm(dim, eps=1e-6)
        self.mlp = tnn.Sequential(tnn.SiLU(), tnn.Linear(dim, 2 * dim))

    def forward(self, x, mod):  # x (B, N, C), mod (B, C)
        shift, scale = self.mlp(mod).chunk(2, dim=-1)  # shift first, then scale
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


class TCondBlock(tnn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.norm1, self.norm2 = TModLN(dim), TModLN(dim)
        self.attn = TSelfAttn(dim, heads)
        self.mlp = TMlp(dim, 4 * dim, dim)

    def forward(self, x, mod, pos):
        x = x + self.attn(self.norm1(x, mod), pos)
        return x + self.mlp(self.norm2(x, mod))


def t_up2(x):
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class TResidualConvUnit(tnn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1 = tnn.Conv2d(c, c, 3, padding=1)
        self.conv2 = tnn.Conv2d(c, c, 3, padding=1)

    def forward(self, x):
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class TFusion(tnn.Module):
    def __init__(self, c=dpt_head.FEATURE_DIM):
        super().__init__()
        self.resConfUnit1, self.resConfUnit2 = TResidualConvUnit(c), TResidualConvUnit(c)
        self.out_conv = tnn.Conv2d(c, c, 1)

    def forward(self, x, skip=None):
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        return self.out_conv(t_up2(self.resConfUnit2(x)))


class TUp2(tnn.Module):
    def forward(self, x):
        return t_up2(x)


class TDPT(tnn.Module):
    """DPT adapter: reassemble four token maps, fuse from coarse to fine, regress ``num_channels``."""

    def __init__(self, token_dims, num_channels):
        super().__init__()
        d, fd, last = dpt_head.LAYER_DIMS, dpt_head.FEATURE_DIM, dpt_head.LAST_DIM
        self.act_postprocess = tnn.ModuleList(
            [
                tnn.Sequential(tnn.Conv2d(token_dims[0], d[0], 1), tnn.ConvTranspose2d(d[0], d[0], 4, stride=4)),
                tnn.Sequential(tnn.Conv2d(token_dims[1], d[1], 1), tnn.ConvTranspose2d(d[1], d[1], 2, stride=2)),
                tnn.Sequential(tnn.Conv2d(token_dims[2], d[2], 1)),
                tnn.Sequential(tnn.Conv2d(token_dims[3], d[3], 1), tnn.Conv2d(d[3], d[3], 3, stride=2, padding=1)),
            ]
        )
        self.scratch = tnn.Module()
        for i in range(4):
            setattr(self.scratch, f"layer{i + 1}_rn", tnn.Conv2d(d[i], fd, 3, padding=1, bias=False))
            setattr(self.scratch, f"refinenet{i + 1}", TFusion(fd))
        self.head = tnn.Sequential(
            tnn.Conv2d(fd, fd // 2, 3, padding=1),
            TUp2(),
            tnn.Conv2d(fd // 2, last, 3, padding=1),
            tnn.ReLU(),
            tnn.Conv2d(last, num_channels, 1),
        )

    def forward(self, tokens, hp, wp):
        maps = [t.reshape(t.shape[0], hp, wp, t.shape[-1]).permute(0, 3, 1, 2) for t in tokens]
        l1, l2, l3, l4 = [self.act_postprocess[i](m) for i, m in enumerate(maps)]
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(l1), s.layer2_rn(l2), s.layer3_rn(l3), s.layer4_rn(l4)
        p4 = s.refinenet4(l4)[:, :, : l3.shape[2], : l3.shape[3]]
        p1 = s.refinenet1(s.refinenet2(s.refinenet3(p4, l3), l2), l1)
        return self.head(p1)


# --------------------------------------------------------------------------------------------- 1. RoPE
def test_rope_negative_positions_match_curope_layout():
    rng = np.random.default_rng(0)
    n, h, dh = 23, 3, 16
    x = rng.standard_normal((n, h, dh)).astype(np.float32) * 2
    pos = random_positions(rng, n)
    assert (pos < 0).sum() > 3, "test needs several negative positions"
    ref = t2n(torch_rope(torch.from_numpy(x).permute(1, 0, 2)[None], torch.from_numpy(pos)[None].long()))[0]
    ours = np.asarray(layers.rope_2d(jnp.asarray(x), jnp.asarray(pos), BASE))
    check(ours, ref.transpose(1, 0, 2), "rope_2d vs torch curope layout, positions in [-3, 20]", 1e-6)

    # Position -1 is a rotation by -inv_freq, computed here in float64 straight from the definition ...
    q = dh // 4
    inv_freq = 1.0 / BASE ** (np.arange(q) / q)
    x64 = x[0].astype(np.float64)
    want = np.empty_like(x64)
    for half in range(2):
        u, v = x64[:, half * 2 * q : half * 2 * q + q], x64[:, half * 2 * q + q : (half + 1) * 2 * q]
        c, s = np.cos(-inv_freq), np.sin(-inv_freq)
        want[:, half * 2 * q : half * 2 * q + q] = u * c - v * s
        want[:, half * 2 * q + q : (half + 1) * 2 * q] = v * c + u * s
    check(ours[0], want, "rope_2d at (-1, -1) vs float64 rotation by -inv_freq", 1e-6)
    # ... and not the rotation of the largest table index (what a cos/sin table lookup with a wrapped -1 gives).
    wrapped = layers.rope_2d(jnp.asarray(x[:1]), jnp.asarray([[pos.max(), pos.max()]], jnp.int32), BASE)
    check_differs(ours[:1], wrapped, f"rope at -1 vs rope at max index {pos.max()} (table wrap)", 0.1)


def test_rope_fp16_rounding_path():
    rng = np.random.default_rng(1)
    n, h, dh = 19, 2, 32
    x = (rng.standard_normal((n, h, dh)) * 3).astype(np.float32)
    pos = random_positions(rng, n)
    tx = torch.from_numpy(x).permute(1, 0, 2)[None]
    ref = t2n(torch_rope(tx.half(), torch.from_numpy(pos)[None].long()).float())[0].transpose(1, 0, 2)
    ours = np.asarray(layers.apply_rope(jnp.asarray(x), jnp.asarray(pos), BASE, fp16=True))
    check(ours, ref, "apply_rope(fp16=True) vs torch half -> rope fp32 -> half", 1e-6)
    # The float16 rounding is visible: the float32 path differs by about one half-precision ulp.
    plain = np.asarray(layers.apply_rope(jnp.asarray(x), jnp.asarray(pos), BASE, fp16=False))
    check_differs(plain, ref, "apply_rope(fp16=False) vs the float16 reference", 1e-4)
    assert np.array_equal(np.asarray(layers.apply_rope(jnp.asarray(x), None, BASE, True)), x), "no pos: not identity"


# --------------------------------------------------------------------------------------------- 2. GELU
def test_gelu_is_exact_erf_form():
    rng = np.random.default_rng(2)
    x = np.concatenate([np.linspace(-8, 8, 2001), rng.standard_normal(500) * 3]).astype(np.float32)
    ref = t2n(tnn.GELU()(torch.from_numpy(x)))
    ours = np.asarray(layers.gelu(jnp.asarray(x)))
    check(ours, ref, "gelu vs torch.nn.GELU()", 1e-6, abs_bar=1e-6)
    tanh = t2n(tnn.GELU(approximate="tanh")(torch.from_numpy(x)))
    err = float(np.abs(ours - tanh).max())
    print(f"[differs] gelu vs tanh approximation: max abs {err:.3g}")
    assert err > 1e-4, f"gelu vs tanh-approx GELU: max abs {err:.3g}, expected > 1e-4"


# --------------------------------------------------------------------------------------------- 3. LayerNorm
def _torch_ln(x, scale, bias, eps):
    ln = tnn.LayerNorm(x.shape[-1], eps=eps)
    with torch.no_grad():
        ln.weight.copy_(torch.from_numpy(scale))
        ln.bias.copy_(torch.from_numpy(bias))
    return t2n(ln(torch.from_numpy(x)))


def _flax_ln(module, x, scale, bias):
    return np.asarray(
        jax.jit(module.apply)({"params": {"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)}}, jnp.asarray(x))
    )


def test_layer_norm_matches_torch():
    rng = np.random.default_rng(3)
    c = 48
    scale = (1 + 0.3 * rng.standard_normal(c)).astype(np.float32)
    bias = (0.3 * rng.standard_normal(c)).astype(np.float32)
    x = rng.standard_normal((11, c)).astype(np.float32)
    check(
        _flax_ln(layers.layer_norm(), x, scale, bias),
        _torch_ln(x, scale, bias, 1e-6),
        "layer_norm vs torch LayerNorm(eps=1e-6), N(0,1) input",
        1e-6,
    )

    # Large mean: no float32 LayerNorm can centre a row better than about ulp(mean), so the bar is set by that
    # condition (8 ulp(1000) * max|scale| / min row std ~ 1e-3 abs); the one-pass E[x^2] - E[x]^2 variance loses
    # every digit there (error ~1), which is why layer_norm() asks flax for the two-pass variance.
    big = (1000 + rng.standard_normal((11, c))).astype(np.float32)
    ref_big = _torch_ln(big, scale, bias, 1e-6)
    b64 = big.astype(np.float64)
    centred = b64 - b64.mean(-1, keepdims=True)
    truth = centred / np.sqrt((centred**2).mean(-1, keepdims=True) + 1e-6) * scale + bias
    cond_bar = 8 * float(np.spacing(np.float32(1000))) * float(np.abs(scale).max()) / float(centred.std(-1).min())
    ours_big = _flax_ln(layers.layer_norm(), big, scale, bias)
    check(ours_big, ref_big, "layer_norm vs torch LayerNorm, input 1000 + N(0,1)", 1.0, abs_bar=cond_bar)
    check(ours_big, truth, "layer_norm vs float64 LayerNorm, input 1000 + N(0,1)", 1.0, abs_bar=cond_bar)
    check(ref_big, truth, "torch LayerNorm vs float64 LayerNorm, input 1000 + N(0,1)", 1.0, abs_bar=cond_bar)
    fast = nn.LayerNorm(epsilon=1e-6, use_fast_variance=True)
    check_differs(_flax_ln(fast, big, scale, bias), ref_big, "one-pass-variance LayerNorm on 1000 + N(0,1)", 0.1)

    # eps matters on small-variance rows: eps=1e-5 instead of 1e-6 is measurably off.
    small = (1e-3 * rng.standard_normal((11, c))).astype(np.float32)
    ref_small = _torch_ln(small, scale, bias, 1e-6)
    check(
        _flax_ln(layers.layer_norm(), small, scale, bias),
        ref_small,
        "layer_norm vs torch LayerNorm, input 1e-3 * N(0,1)",
        1e-6,
    )
    check_differs(
        _flax_ln(layers.layer_norm(eps=1e-5), small, scale, bias),
        ref_small,
        "LayerNorm eps=1e-5 vs eps=1e-6 on 1e-3 * N(0,1)",
        1e-2,
    )


# --------------------------------------------------------------------------------------------- 4. attention blocks
def _tokens(rng, n, c, scale=1.0):
    return (rng.standard_normal((n, c)) * scale).astype(np.float32)


@pytest.mark.parametrize("fp16", [False, True], ids=["fp32_rope", "fp16_rope"])
def test_encoder_block_matches_torch(fp16):
    rng = np.random.default_rng(4)
    n, c, heads = 9, 32, 4
    x, pos = _tokens(rng, n, c), random_positions(rng, n)
    tm = randomize(TEncoderBlock(c, heads, fp16=fp16), 40)
    ref = t2n(tm(torch.from_numpy(x)[None], torch.from_numpy(pos)[None].long()))[0]
    fm = layers.EncoderBlock(heads, 4.0, BASE, fp16)
    params = flax_params(tm)
    assert_same_tree(params, fm, jnp.asarray(x), jnp.asarray(pos))
    ours = jax.jit(fm.apply)(params, jnp.asarray(x), jnp.asarray(pos))
    check(ours, ref, f"EncoderBlock (fp16_rope={fp16}) vs torch", 2e-6)


def test_self_attention_and_mlp_match_torch():
    rng = np.random.default_rng(5)
    n, c, heads = 8, 32, 2
    x, pos = _tokens(rng, n, c), random_positions(rng, n)
    ta = randomize(TSelfAttn(c, heads), 50)
    fa = layers.SelfAttention(heads, BASE)
    params = flax_params(ta)
    assert_same_tree(params, fa, jnp.asarray(x), jnp.asarray(pos))
    check(
        jax.jit(fa.apply)(params, jnp.asarray(x), jnp.asarray(pos)),
        t2n(ta(torch.from_numpy(x)[None], torch.from_numpy(pos)[None].long()))[0],
        "SelfAttention vs torch",
        1e-6,
    )
    tmlp = randomize(TMlp(c, 3 * c, c + 5), 51)
    fmlp = layers.Mlp(3 * c, c + 5)
    check(jax.jit(fmlp.apply)(flax_params(tmlp), jnp.asarray(x)), t2n(tmlp(torch.from_numpy(x))), "Mlp vs torch", 1e-6)


def test_decoder_block_and_head_averaged_logits_match_torch():
    rng = np.random.default_rng(6)
    nq, nk, c, heads = 10, 7, 32, 4
    x, y = _tokens(rng, nq, c), _tokens(rng, nk, c, 2.0)
    xpos, ypos = random_positions(rng, nq), random_positions(rng, nk, pose_first=False)
    tm = randomize(TDecoderBlock(c, heads), 60)
    ref, ref_logits = tm(
        torch.from_numpy(x)[None],
        torch.from_numpy(y)[None],
        torch.from_numpy(xpos)[None].long(),
        torch.from_numpy(ypos)[None].long(),
    )
    ref, ref_logits = t2n(ref)[0], t2n(ref_logits)[0]  # (Nq, C), (H, Nq, Nk)
    fm = layers.DecoderBlock(heads, 4.0, BASE)
    params = flax_params(tm)
    args = tuple(jnp.asarray(a) for a in (x, y, xpos, ypos))
    assert_same_tree(params, fm, *args)
    ours, mean_logits, mean_abs_logits = jax.jit(fm.apply)(params, *args)
    check(ours, ref, "DecoderBlock tokens vs torch", 2e-6)
    check(mean_logits, ref_logits.mean(0), "DecoderBlock head-mean cross logits vs torch", 2e-6)
    check(mean_abs_logits, np.abs(ref_logits).mean(0), "DecoderBlock head-mean |cross logits| vs torch", 2e-6)
    # abs-then-mean is a different quantity from abs(mean) (the TTSA3R magnitude): the test tells them apart.
    check_differs(mean_abs_logits, np.abs(ref_logits.mean(0)), "mean|logits| vs |mean logits|", 1e-2)


def test_cross_attention_logits_use_query_and_key_positions():
    rng = np.random.default_rng(7)
    nq, nk, c, heads = 6, 5, 16, 2
    x, y = _tokens(rng, nq, c), _tokens(rng, nk, c)
    xpos, ypos = random_positions(rng, nq), random_positions(rng, nk, pose_first=False)
    tm = randomize(TCrossAttn(c, heads), 70)
    ref, ref_logits = tm(
        *(torch.from_numpy(a)[None] for a in (x, y)),
        torch.from_numpy(xpos)[None].long(),
        torch.from_numpy(ypos)[None].long(),
    )
    fm = layers.CrossAttention(heads, BASE)
    run = jax.jit(fm.apply)
    out, logits = run(flax_params(tm), *(jnp.asarray(a) for a in (x, y, xpos, ypos)))
    check(out, t2n(ref)[0], "CrossAttention output vs torch", 1e-6)
    check(logits, t2n(ref_logits)[0], "CrossAttention per-head logits vs torch", 1e-6)
    _, swapped = run(flax_params(tm), *(jnp.asarray(a) for a in (x, y, ypos[:1].repeat(nq, 0), xpos[:nk])))
    check_differs(swapped, t2n(ref_logits)[0], "CrossAttention logits with wrong positions", 1e-2)


# --------------------------------------------------------------------------------------------- 5. adaLN
def test_modln_and_condition_modulation_block_match_torch():
    rng = np.random.default_rng(8)
    n, c, heads = 7, 32, 4
    x, mod, pos = _tokens(rng, n, c), _tokens(rng, 1, c, 2.0)[0], random_positions(rng, n, 0, 9, False)
    tln = randomize(TModLN(c), 80)
    fln = layers.ModLN()
    params = flax_params(tln)
    assert_same_tree(params, fln, jnp.asarray(x), jnp.asarray(mod))
    run = jax.jit(fln.apply)
    check(
        run(params, jnp.asarray(x), jnp.asarray(mod)),
        t2n(tln(torch.from_numpy(x)[None], torch.from_numpy(mod)[None]))[0],
        "ModLN vs torch",
        1e-6,
    )
    # shift comes first: a ModLN reading (scale, shift) would differ.
    p_sw = jax.tree_util.tree_map(lambda a: a, params)
    k, b = params["params"]["mlp_1"]["kernel"], params["params"]["mlp_1"]["bias"]
    p_sw["params"]["mlp_1"] = {
        "kernel": jnp.concatenate([k[:, c:], k[:, :c]], 1),
        "bias": jnp.concatenate([b[c:], b[:c]]),
    }
    check_differs(
        run(p_sw, jnp.asarray(x), jnp.asarray(mod)),
        t2n(tln(torch.from_numpy(x)[None], torch.from_numpy(mod)[None]))[0],
        "ModLN with (scale, shift)",
        1e-2,
    )

    tb = randomize(TCondBlock(c, heads), 81)
    fb = layers.ConditionModulationBlock(heads, 4.0, BASE)
    params = flax_params(tb)
    args = tuple(jnp.asarray(a) for a in (x, mod, pos))
    assert_same_tree(params, fb, *args)
    ref = t2n(tb(torch.from_numpy(x)[None], torch.from_numpy(mod)[None], torch.from_numpy(pos)[None].long()))[0]
    check(jax.jit(fb.apply)(params, *args), ref, "ConditionModulationBlock vs torch", 2e-6)


# --------------------------------------------------------------------------------------------- 6. bilinear x2
@pytest.mark.parametrize("hw", [(3, 5), (4, 6), (1, 5), (6, 1), (1, 1)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_upsample2x_align_corners_matches_torch(hw):
    rng = np.random.default_rng(9)
    x = rng.standard_normal((*hw, 3)).astype(np.float32)
    ref = t2n(t_up2(torch.from_numpy(x).permute(2, 0, 1)[None]))[0].transpose(1, 2, 0)
    ours = np.asarray(jax.jit(dpt_head.upsample2x_align_corners)(jnp.asarray(x)))
    check(ours, ref, f"upsample2x_align_corners {hw[0]}x{hw[1]} vs torch", 1e-6)
    if min(hw) > 1:
        half_pixel = jax.image.resize(jnp.asarray(x), (2 * hw[0], 2 * hw[1], 3), "bilinear")
        check_differs(half_pixel, ref, f"jax.image.resize bilinear {hw[0]}x{hw[1]} vs align_corners", 0.05)


# --------------------------------------------------------------------------------------------- 7. conv layouts
@pytest.mark.parametrize("k", [4, 2])
def test_conv_transpose_kernel_flip(k):
    rng = np.random.default_rng(10 + k)
    ci, co, h, w = 5, 6, 3, 4
    x = rng.standard_normal((h, w, ci)).astype(np.float32)
    tm = randomize(tnn.ConvTranspose2d(ci, co, k, stride=k), 100 + k)
    ref = t2n(tm(torch.from_numpy(x).permute(2, 0, 1)[None]))[0].transpose(1, 2, 0)
    wt, b = t2n(tm.weight), t2n(tm.bias)
    fm = nn.ConvTranspose(co, (k, k), strides=(k, k), padding="VALID")
    run = lambda kern: np.asarray(
        jax.jit(fm.apply)(
            {"params": {"kernel": jnp.asarray(kern), "bias": jnp.asarray(b)}},
            jnp.asarray(x),
        )
    )
    check(run(key_table.to_flax("conv_transpose", wt)), ref, f"ConvTranspose k{k} s{k} vs torch", 1e-6)
    check_differs(run(wt.transpose(2, 3, 0, 1)), ref, f"ConvTranspose k{k} without the kernel flip", 0.1)


@pytest.mark.parametrize(
    "ksize,stride,hw",
    [(3, 1, (5, 7)), (3, 2, (5, 7)), (3, 2, (4, 6)), (1, 1, (5, 3))],
    ids=["3x3s1", "3x3s2_odd", "3x3s2_even", "1x1"],
)
def test_conv2d_layout(ksize, stride, hw):
    rng = np.random.default_rng(20 + ksize + stride)
    ci, co = 5, 7
    x = rng.standard_normal((*hw, ci)).astype(np.float32)
    tm = randomize(tnn.Conv2d(ci, co, ksize, stride=stride, padding=ksize // 2), 200 + ksize + stride)
    ref = t2n(tm(torch.from_numpy(x).permute(2, 0, 1)[None]))[0].transpose(1, 2, 0)
    fm = dpt_head.conv3x3(co, strides=stride) if ksize == 3 else dpt_head.conv1x1(co)
    params = {
        "params": {"kernel": jnp.asarray(key_table.to_flax("conv", t2n(tm.weight))), "bias": jnp.asarray(t2n(tm.bias))}
    }
    check(
        jax.jit(fm.apply)(params, jnp.asarray(x)), ref, f"Conv2d {ksize}x{ksize} stride {stride} on {hw} vs torch", 1e-6
    )


def test_key_table_round_trip_bit_exact():
    rng = np.random.default_rng(30)
    shapes = {
        "linear": (7, 5),
        "conv": (6, 4, 3, 2),
        "conv_transpose": (4, 6, 2, 3),
        "layernorm": (9,),
        "embedding": (8, 5),
        "param": (1, 1, 5),
    }
    assert set(key_table.TO_FLAX) == set(key_table.TO_TORCH) == set(shapes)
    for kind, shape in shapes.items():
        w = rng.standard_normal(shape).astype(np.float32)
        back = key_table.to_torch(kind, key_table.to_flax(kind, w))
        assert back.dtype == w.dtype and np.array_equal(back, w), f"{kind}: to_torch(to_flax(w)) != w"
    # the layouts themselves
    assert key_table.to_flax("linear", np.zeros((7, 5), np.float32)).shape == (5, 7)
    assert key_table.to_flax("conv", np.zeros((6, 4, 3, 2), np.float32)).shape == (3, 2, 4, 6)
    assert key_table.to_flax("conv_transpose", np.zeros((4, 6, 2, 3), np.float32)).shape == (2, 3, 4, 6)


# --------------------------------------------------------------------------------------------- 8. DPT
def test_feature_fusion_block_matches_torch():
    rng = np.random.default_rng(40)
    c = dpt_head.FEATURE_DIM
    x = rng.standard_normal((3, 5, c)).astype(np.float32)
    skip = rng.standard_normal((3, 5, c)).astype(np.float32)
    tm = randomize(TFusion(c), 400)
    fm = dpt_head.FeatureFusionBlock()
    params = flax_params(tm)
    assert_same_tree(params, fm, jnp.asarray(x), jnp.asarray(skip))
    to_t = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None]
    with torch.no_grad():
        ref = t2n(tm(to_t(x), to_t(skip)))[0].transpose(1, 2, 0)
        ref_noskip = t2n(tm(to_t(x)))[0].transpose(1, 2, 0)
    run = jax.jit(fm.apply)
    check(run(params, jnp.asarray(x), jnp.asarray(skip)), ref, "FeatureFusionBlock with skip vs torch", 1e-6)
    check(run(params, jnp.asarray(x)), ref_noskip, "FeatureFusionBlock without skip vs torch", 1e-6)


TOKEN_DIMS = (12, 8, 8, 8)


@pytest.fixture(scope="module")
def dpt_pair():
    """One random torch DPT adapter (4 output channels) and its converted flax params, shared by the grid cases."""
    tm = randomize(TDPT(TOKEN_DIMS, 4), 410)
    return tm, flax_params(tm)


@pytest.mark.parametrize("grid", [(3, 6), (4, 4)], ids=["3x6_crop", "4x4"])
def test_dpt_adapter_matches_torch(grid, dpt_pair):
    rng = np.random.default_rng(41)
    hp, wp = grid
    patch, nc = 16, 4
    tm, params = dpt_pair
    tokens = [rng.standard_normal((hp * wp, d)).astype(np.float32) for d in TOKEN_DIMS]
    fm = dpt_head.DPTAdapter(nc, patch)
    hw = (hp * patch, wp * patch)
    assert_same_tree(params, fm, [jnp.asarray(t) for t in tokens], hw)
    with torch.no_grad():
        ref = t2n(tm([torch.from_numpy(t)[None] for t in tokens], hp, wp))[0].transpose(1, 2, 0)
    ours = jax.jit(fm.apply, static_argnums=2)(params, [jnp.asarray(t) for t in tokens], hw)
    assert ref.shape == (*hw, nc)
    check(ours, ref, f"DPTAdapter on a {hp}x{wp} grid vs torch", 5e-6)


# --------------------------------------------------------------------------------------------- 9. pixel shuffle
def test_unpatchify_is_pixel_shuffle():
    rng = np.random.default_rng(50)
    hp, wp, p, c = 3, 2, 4, 3
    feat = rng.standard_normal((hp * wp, c * p * p)).astype(np.float32)
    t = torch.from_numpy(feat)[None].transpose(-1, -2).reshape(1, c * p * p, hp, wp)
    ref = t2n(F.pixel_shuffle(t, p))[0].transpose(1, 2, 0)  # (H, W, C)
    ours = np.asarray(linear_head.unpatchify(jnp.asarray(feat), hp, wp, p))
    assert ours.shape == ref.shape and np.array_equal(ours, ref), "unpatchify != pixel_shuffle (not bit exact)"
    MEASURED["unpatchify vs pixel_shuffle"] = (float(np.abs(ours - ref).max()), 0.0)
    swapped = feat.reshape(hp, wp, c, p, p).transpose(0, 4, 1, 3, 2).reshape(hp * p, wp * p, c)
    check_differs(swapped, ref, "unpatchify with i/j swapped vs pixel_shuffle", 0.1)


# --------------------------------------------------------------------------------------------- 10. postprocess
def _t_points(v, pos_z):
    if pos_z:
        v = v * torch.sign(v[..., -1:])
    d = v.norm(dim=-1, keepdim=True)
    return v / d.clip(min=1e-8) * torch.expm1(d)


def test_postprocess_matches_torch():
    points_exp = jax.jit(postprocess.points_exp, static_argnums=1)
    conf_exp = jax.jit(postprocess.conf_exp, static_argnums=(1, 2))
    rgb_sigmoid, pose_exp = jax.jit(postprocess.rgb_sigmoid), jax.jit(postprocess.pose_exp)
    rng = np.random.default_rng(60)
    raw = (rng.standard_normal((5, 7, 4)) * 1.5).astype(np.float32)
    raw[0, 0, :3] = 0.0  # zero vector
    raw[1, 1, 2] = 0.0  # z == 0: sign 0 zeroes the point under pos_z
    tr = torch.from_numpy(raw)
    assert (raw[..., 2] < 0).any()
    for pos_z in (False, True):
        check(
            points_exp(jnp.asarray(raw[..., :3]), pos_z),
            t2n(_t_points(tr[..., :3], pos_z)),
            f"points_exp(pos_z={pos_z}) vs torch",
            1e-6,
        )
    check_differs(
        points_exp(jnp.asarray(raw[..., :3]), True),
        t2n(_t_points(tr[..., :3], False)),
        "points_exp pos_z=True vs pos_z=False",
        0.1,
    )
    assert float(np.abs(np.asarray(points_exp(jnp.asarray(raw[..., :3]), True))[1, 1]).max()) == 0.0

    conf_ref = t2n(1.0 + tr[..., 3].exp().clip(max=float("inf")))
    check(conf_exp(jnp.asarray(raw[..., 3])), conf_ref, "conf_exp(1, inf) vs torch", 1e-6)
    check(
        conf_exp(jnp.asarray(raw[..., 3]), 1.0, 3.0),
        t2n(1.0 + tr[..., 3].exp().clip(max=2.0)),
        "conf_exp(1, 3) vs torch",
        1e-6,
    )
    rgb_ref = t2n((torch.sigmoid(tr[..., :3]) * (1 - 2e-6) + 1e-6 - 0.5) * 2)
    check(rgb_sigmoid(jnp.asarray(raw[..., :3])), rgb_ref, "rgb_sigmoid vs torch", 1e-6)

    raw7 = (rng.standard_normal((6, 7)) * 0.8).astype(np.float32)
    raw7[0, 3] = -abs(raw7[0, 3]) - 0.5  # negative real part: must be flipped
    raw7[1, 3] = abs(raw7[1, 3]) + 0.5
    raw7[2, :3] = 0.0  # zero translation
    t7 = torch.from_numpy(raw7)
    t, q = t7[..., :3], t7[..., 3:]
    d = t.norm(dim=-1, keepdim=True)
    q = F.normalize(q, p=2, dim=-1)
    pose_ref = t2n(torch.cat([t * (torch.expm1(d) / d.clip(min=1e-8)), torch.where(q[..., :1] < 0, -q, q)], -1))
    ours = np.asarray(pose_exp(jnp.asarray(raw7)))
    check(ours, pose_ref, "pose_exp vs torch", 1e-6)
    assert (ours[:, 3] >= 0).all() and ours[0, 3] > 0, "quaternion real part not made non-negative"
    np.testing.assert_allclose(np.linalg.norm(ours[:, 3:], axis=-1), 1.0, rtol=1e-6)
