#!/usr/bin/env python3
"""PyTorch reference of the UniMPA policy, for timing the Rust/candle implementation.

This is a from-scratch PyTorch (eager, float32) re-implementation of the network in
`model/src/policy.rs` (+ `multistream.rs`, `nn.rs`, `vision.rs`, `memory.rs::Mlp`):

    images -> SigLIP-like ViT -> projector --+
    instruction ids -> Gemma embedding * sqrt(w) +-> Gemma backbone      (block 0, prefix)
    N_w zero-init transition queries ----------> World Expert (UniMPA)   (block 1)
    state token + noisy action tokens ---------> action expert, adaRMS   (block 2; 1 for the baseline)

Every stream has its own Gemma weights; in each layer all streams meet in ONE attention over
the concatenated keys/values under a cumulative block mask. The parameter names are the Rust
checkpoint keys, so a `weights.safetensors` written by `unimpa bench train-step --export DIR`
loads here with `strict=True`.

It is only a speed reference (`unimpa bench train-step|infer --reference FILE`): it is never
imported by the library and never run in CI. `--parity DIR` first shows that it computes the
same numbers as the Rust build (losses, gradient norm, one inference chunk).

    python benches/pytorch_reference.py --preset small --parity /work/exp/torch-parity/small
    python benches/pytorch_reference.py --preset small --threads 2 --json torch-small.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, replace
from typing import Optional


def _omp_wait_policy(argv: list) -> str:
    """The --omp-wait-policy value, read before torch loads (see main's argparse)."""
    for i, a in enumerate(argv):
        if a.startswith("--omp-wait-policy="):
            return a.split("=", 1)[1]
        if a == "--omp-wait-policy" and i + 1 < len(argv):
            return argv[i + 1]
    return "passive"


if __name__ == "__main__":
    # OpenMP reads OMP_WAIT_POLICY once, when torch's OpenMP runtime starts: it must be set
    # before the import. With the default (active) policy, idle workers spin; on a machine
    # where anything else runs, a 2-thread train step of `small` measured 10-20x slower than
    # with passive waiting (the same trap as candle's spinning barrier pool, docs/benchmarks.md, "CPU speed").
    os.environ["OMP_WAIT_POLICY"] = _omp_wait_policy(sys.argv[1:]).upper()

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class GemmaCfg:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    rms_eps: float = 1e-6


@dataclass(frozen=True)
class VisionCfg:
    image_size: int
    patch_size: int
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    layer_norm_eps: float = 1e-6

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass(frozen=True)
class WorldCfg:
    expert: GemmaCfg
    tokens: int
    latent_views: int
    latent_tokens: int
    latent_dim: int


@dataclass(frozen=True)
class PolicyCfg:
    preset: str
    vision: VisionCfg
    backbone: GemmaCfg
    action_expert: GemmaCfg
    views: int
    vocab_size: int
    max_text_tokens: int
    chunk: int
    state_dim: int = 4
    action_dim: int = 4
    denoise_steps: int = 10
    rope_theta: float = 10_000.0
    world: Optional[WorldCfg] = None
    # The presets below all use state_encoding = suffix_token (one `state_proj` token at the head
    # of the action block) and time_conditioning = ada_rms; only those are implemented here.


def _base_preset(name: str) -> PolicyCfg:
    # Mirrors `PolicyConfig::preset` in model/src/config.rs (keep the two in sync).
    if name == "tiny":
        return PolicyCfg(
            preset="tiny",
            vision=VisionCfg(32, 16, 32, 1, 64, 2),
            backbone=GemmaCfg(32, 2, 64, 2, 1, 16),
            action_expert=GemmaCfg(24, 2, 48, 2, 1, 16),
            views=2,
            vocab_size=512,
            max_text_tokens=8,
            chunk=4,
        )
    if name == "small":
        return PolicyCfg(
            preset="small",
            vision=VisionCfg(64, 16, 96, 2, 192, 4),
            backbone=GemmaCfg(128, 4, 256, 4, 1, 32),
            action_expert=GemmaCfg(64, 4, 128, 4, 1, 32),
            views=2,
            vocab_size=1024,
            max_text_tokens=12,
            chunk=10,
        )
    raise ValueError(f"unknown base preset {name!r}")


def model_preset(name: str) -> PolicyCfg:
    """A model preset of config.rs: `tiny`, `small`, `unimpa-tiny`, `unimpa-small`."""
    if name.startswith("unimpa-"):
        base = _base_preset(name[len("unimpa-"):])
        # unimpa-*: the baseline plus a World Expert shaped like its action expert,
        # latent head onto vjepa-small (16 x 128) / tiny (4 x 64) features per view.
        tokens, dim = (16, 128) if base.preset == "small" else (4, 64)
        world = WorldCfg(base.action_expert, tokens, base.views, tokens, dim)
        return replace(base, preset=name, world=world)
    return _base_preset(name)


# The bench's names, as in cli/src/bench_model.rs::model_preset.
BENCH_PRESETS = {"small": "unimpa-small", "tiny": "unimpa-tiny", "baseline-small": "small", "baseline-tiny": "tiny"}


# --------------------------------------------------------------------------- small layers


class Node(nn.Module):
    """A plain container: its attributes become state-dict prefixes (`a.b.c.weight`)."""

    def __init__(self, **children: nn.Module):
        super().__init__()
        for k, v in children.items():
            setattr(self, k, v)


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    return F.gelu(x, approximate="tanh")


# "sdpa": torch's F.scaled_dot_product_attention; "math": two matmuls around a softmax, as
# multistream.rs / fused.rs compute it. Same numbers; which is faster depends on shapes and
# threads (--attention).
ATTENTION = "sdpa"
MASKED = -1e30  # additive logit of a masked key in the "math" path (exp underflows to 0)


def attention(q, k, v, mask=None):
    """softmax(q k^T / sqrt(Dh) + mask) v for q [B, H, T, Dh], k, v [B, Hkv, S, Dh] and a
    boolean mask [B, 1, T, S] (True = attend). GQA: query head j reads K/V head j // (H / Hkv)."""
    b, h, t, dh = q.shape
    hkv = k.shape[1]
    if ATTENTION == "sdpa":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=hkv != h)
    rep = h // hkv
    # Fold the query heads of one K/V group into the token axis (no K/V repeat).
    s = (q * dh**-0.5).reshape(b, hkv, rep * t, dh) @ k.transpose(2, 3)
    s = s.view(b, h, t, -1)
    if mask is not None:
        s = s.masked_fill(~mask, MASKED)
    p = torch.softmax(s, -1).view(b, hkv, rep * t, -1)
    return (p @ v).view(b, h, t, dh)


class GemmaRMSNorm(nn.Module):
    """Gemma's RMSNorm: the weight is stored zero-centred and applied as `(1 + w)`."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(dim))
        self.eps = eps

    def forward(self, x, cond=None):
        return F.rms_norm(x, (x.shape[-1],), self.weight + 1.0, self.eps), None


class AdaRMSNorm(nn.Module):
    """pi0.5's adaptive RMSNorm (nn.rs::AdaRmsNorm).

    `dense(cond)` [B, 3W] = (scale | shift | gate), in that order along the last dim:
        y    = rms_normalize(x) * (1 + scale) + shift      (no learned weight of its own)
        gate multiplies the residual branch that follows:  x + gate * f(y)
    For the stream's final `norm` only y is used (its gate rows get zero gradient, as in Rust).
    """

    def __init__(self, dim: int, cond_dim: int, eps: float):
        super().__init__()
        self.dense = nn.Linear(cond_dim, 3 * dim)
        self.dim, self.eps = dim, eps

    def forward(self, x, cond):
        m = self.dense(cond).unsqueeze(1)  # [B, 1, 3W]
        scale, shift, gate = m.split(self.dim, dim=-1)
        y = F.rms_norm(x, (self.dim,), None, self.eps) * (1.0 + scale) + shift
        return y, gate


def make_norm(dim: int, cond_dim: Optional[int], eps: float) -> nn.Module:
    return AdaRMSNorm(dim, cond_dim, eps) if cond_dim is not None else GemmaRMSNorm(dim, eps)


def gated_residual(x, y, gate):
    return x + y if gate is None else x + y * gate


class GeGLU(nn.Module):
    """Gemma's MLP: down(gelu_tanh(gate(x)) * up(x))."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.gate_proj = nn.Linear(width, hidden, bias=False)
        self.up_proj = nn.Linear(width, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, width, bias=False)

    def forward(self, x):
        return self.down_proj(gelu_tanh(self.gate_proj(x)) * self.up_proj(x))


class Mlp(nn.Module):
    """memory.rs::Mlp: fc2(gelu_tanh(fc1(x))), both biased (the per-view latent head h_lat)."""

    def __init__(self, i: int, h: int, o: int):
        super().__init__()
        self.fc1 = nn.Linear(i, h)
        self.fc2 = nn.Linear(h, o)

    def forward(self, x):
        return self.fc2(gelu_tanh(self.fc1(x)))


# --------------------------------------------------------------------------- vision tower


class VisionLayer(nn.Module):
    """Pre-LN SigLIP encoder layer: biased MHA (no mask), tanh-GELU MLP."""

    def __init__(self, c: VisionCfg):
        super().__init__()
        w = c.width
        self.heads = c.num_heads
        self.layer_norm1 = nn.LayerNorm(w, eps=c.layer_norm_eps)
        self.self_attn = Node(
            q_proj=nn.Linear(w, w), k_proj=nn.Linear(w, w), v_proj=nn.Linear(w, w), out_proj=nn.Linear(w, w)
        )
        self.layer_norm2 = nn.LayerNorm(w, eps=c.layer_norm_eps)
        self.mlp = Node(fc1=nn.Linear(w, c.mlp_dim), fc2=nn.Linear(c.mlp_dim, w))

    def forward(self, x):
        n, t, w = x.shape
        a = self.self_attn
        y = self.layer_norm1(x)

        def split(lin):
            return lin(y).view(n, t, self.heads, w // self.heads).transpose(1, 2)

        o = attention(split(a.q_proj), split(a.k_proj), split(a.v_proj))
        x = x + a.out_proj(o.transpose(1, 2).reshape(n, t, w))
        y = self.layer_norm2(x)
        return x + self.mlp.fc2(gelu_tanh(self.mlp.fc1(y)))


class VisionModel(nn.Module):
    """`vision_tower.vision_model`: patch conv + learned positions, encoder, post_layernorm."""

    def __init__(self, c: VisionCfg):
        super().__init__()
        p, w = c.patch_size, c.width
        self.embeddings = Node(
            # Non-overlapping patches: Rust unfolds and matmuls with the same [w, 3, p, p] weight;
            # the conv output's row-major (gy, gx) grid order is its token order.
            patch_embedding=nn.Conv2d(3, w, kernel_size=p, stride=p),
            position_embedding=nn.Embedding(c.tokens_per_image, w),
        )
        self.encoder = Node(layers=nn.ModuleList(VisionLayer(c) for _ in range(c.depth)))
        self.post_layernorm = nn.LayerNorm(w, eps=c.layer_norm_eps)

    def forward(self, pixels):  # [N, 3, S, S] -> [N, (S/p)^2, w]
        e = self.embeddings
        x = e.patch_embedding(pixels).flatten(2).transpose(1, 2) + e.position_embedding.weight
        for layer in self.encoder.layers:
            x = layer(x)
        return self.post_layernorm(x)


# --------------------------------------------------------------------------- multi-stream transformer


class DecoderLayer(nn.Module):
    """One Gemma layer of one stream. `kv_only`: the backbone's last layer, whose outputs nobody
    reads (only its K/V matter), has no q/o projections, no post-attention norm and no MLP."""

    def __init__(self, c: GemmaCfg, cond_dim: Optional[int], kv_only: bool):
        super().__init__()
        w, h, kv, dh = c.width, c.num_heads, c.num_kv_heads, c.head_dim
        self.kv_only = kv_only
        self.input_layernorm = make_norm(w, cond_dim, c.rms_eps)
        attn = dict(k_proj=nn.Linear(w, kv * dh, bias=False), v_proj=nn.Linear(w, kv * dh, bias=False))
        if not kv_only:
            attn["q_proj"] = nn.Linear(w, h * dh, bias=False)
            attn["o_proj"] = nn.Linear(h * dh, w, bias=False)
            self.post_attention_layernorm = make_norm(w, cond_dim, c.rms_eps)
            self.mlp = GeGLU(w, c.mlp_dim)
        self.self_attn = Node(**attn)


class StreamModel(nn.Module):
    """One expert (`<prefix>.model`): `layers.{i}` and, when its outputs are read, `norm`."""

    def __init__(self, c: GemmaCfg, cond_dim: Optional[int], output_used: bool):
        super().__init__()
        self.cfg = c
        self.layers = nn.ModuleList(
            DecoderLayer(c, cond_dim, kv_only=(not output_used and i + 1 == c.depth)) for i in range(c.depth)
        )
        self.norm = make_norm(c.width, cond_dim, c.rms_eps) if output_used else None


@dataclass
class StreamTokens:
    stream: int  # index into JointTransformer.streams
    x: torch.Tensor  # [B, T, width of that stream]
    block: int  # block index of all T tokens (every caller uses one block per input)
    valid: Optional[torch.Tensor] = None  # [B, T] bool key validity; None = all valid
    cond: Optional[torch.Tensor] = None  # [B, C] adaRMS condition


@dataclass
class KVCache:
    """Per-layer K/V of already computed blocks (RoPE applied to k), read and never extended
    in place: all Euler steps read the same cache."""

    layers: list  # [(k, v)], each [B, Hkv, T, Dh]
    blocks: torch.Tensor  # [T] long
    valid: torch.Tensor  # [B, T] bool
    next_pos: torch.Tensor  # [B] long: number of valid cached tokens = next RoPE position

    def concat(self, other: "KVCache") -> "KVCache":
        return KVCache(
            layers=[(torch.cat([k0, k1], 2), torch.cat([v0, v1], 2)) for (k0, v0), (k1, v1) in zip(self.layers, other.layers)],
            blocks=torch.cat([self.blocks, other.blocks]),
            valid=torch.cat([self.valid, other.valid], 1),
            next_pos=other.next_pos,
        )


class Rope:
    """Rotary embedding, Gemma layout: the head dim is split in two halves (not interleaved
    pairs), x -> x * cos + rotate_half(x) * sin with rotate_half(x1 | x2) = (-x2 | x1), the
    frequency table repeated over both halves. inv_freq_i = theta^(-2i / Dh)."""

    def __init__(self, head_dim: int, theta: float):
        half = head_dim // 2
        # f64 then f32, as nn.rs computes the table (angle = pos_f32 * inv_f32).
        self.inv = torch.tensor([1.0 / theta ** (2.0 * i / head_dim) for i in range(half)], dtype=torch.float32)

    def tables(self, pos: torch.Tensor):  # pos [B, T] long -> cos, sin [B, 1, T, Dh]
        a = pos.to(torch.float32).unsqueeze(-1) * self.inv.to(pos.device)
        a = torch.cat([a, a], -1).unsqueeze(1)
        return a.cos(), a.sin()

    @staticmethod
    def apply(x, cos, sin):
        x1, x2 = x.chunk(2, dim=-1)
        return x * cos + torch.cat([-x2, x1], -1) * sin


class JointTransformer:
    """multistream.rs::MultiStream::forward over modules owned by the policy.

    Token / key order: cached tokens, then `inputs` in the given order.
    Mask (cumulative block mask): a query of block b_q sees key k iff
        key_valid[row, k]  and  block[k] <= b_q
    so the prefix (0) sees only itself, world (1) sees prefix + world, actions (2) see all;
    every block is bidirectional inside. Padded text tokens are invalid keys but still queries.
    RoPE positions count valid tokens only: position of token i = number of valid tokens before it
    (cache included), so a padding token shares the position of the next valid one.
    """

    def __init__(self, streams: list[StreamModel], rope_theta: float):
        c = streams[0].cfg
        self.streams = streams
        self.depth, self.h, self.hkv, self.dh = c.depth, c.num_heads, c.num_kv_heads, c.head_dim
        self.rope = Rope(c.head_dim, rope_theta)

    def forward(self, inputs: list[StreamTokens], cache: Optional[KVCache] = None):
        b = inputs[0].x.shape[0]
        dev = inputs[0].x.device
        lens = [s.x.shape[1] for s in inputs]
        new_valid = torch.cat(
            [s.valid if s.valid is not None else torch.ones(b, t, dtype=torch.bool, device=dev) for s, t in zip(inputs, lens)], 1
        )
        new_blocks = torch.cat([torch.full((t,), s.block, dtype=torch.long, device=dev) for s, t in zip(inputs, lens)])
        if cache is not None:
            key_valid = torch.cat([cache.valid, new_valid], 1)
            key_blocks = torch.cat([cache.blocks, new_blocks])
            start = cache.next_pos
        else:
            key_valid, key_blocks = new_valid, new_blocks
            start = torch.zeros(b, dtype=torch.long, device=dev)
        # Exclusive cumulative count of valid tokens -> RoPE positions of the new tokens.
        nv = new_valid.long()
        pos = start.unsqueeze(1) + nv.cumsum(1) - nv
        cos, sin = self.rope.tables(pos)
        # Boolean attention mask (True = attend) of the new tokens' queries: [B, 1, T_new, T_all].
        mask = key_valid[:, None, None, :] & (key_blocks[None, None, None, :] <= new_blocks[None, None, :, None])
        offs = [0]
        for t in lens:
            offs.append(offs[-1] + t)

        h, hkv, dh = self.h, self.hkv, self.dh
        xs = [s.x for s in inputs]
        out_kv = []
        for li in range(self.depth):
            layers = [self.streams[s.stream].layers[li] for s in inputs]
            ks, vs, qs, gates = [], [], [], []
            for i, (s, layer) in enumerate(zip(inputs, layers)):
                t = lens[i]
                y, gate = layer.input_layernorm(xs[i], s.cond)
                c_i, s_i = cos[:, :, offs[i]:offs[i + 1]], sin[:, :, offs[i]:offs[i + 1]]
                a = layer.self_attn

                def heads(lin, n):
                    return lin(y).view(b, t, n, dh).transpose(1, 2)

                ks.append(Rope.apply(heads(a.k_proj, hkv), c_i, s_i))
                vs.append(heads(a.v_proj, hkv))
                qs.append(None if layer.kv_only else Rope.apply(heads(a.q_proj, h), c_i, s_i))
                gates.append(gate)
            k_new, v_new = torch.cat(ks, 2), torch.cat(vs, 2)
            out_kv.append((k_new, v_new))
            if cache is not None:
                k_all = torch.cat([cache.layers[li][0], k_new], 2)
                v_all = torch.cat([cache.layers[li][1], v_new], 2)
            else:
                k_all, v_all = k_new, v_new
            # One attention call for the queries of every stream that has them (Rust makes one
            # per stream with the same keys and mask rows: the same numbers).
            live = [i for i in range(len(inputs)) if qs[i] is not None]
            if not live:
                continue
            if len(live) == len(inputs):
                m = mask
            else:
                m = torch.cat([mask[:, :, offs[i]:offs[i + 1]] for i in live], 2)
            q = torch.cat([qs[i] for i in live], 2)
            att = attention(q, k_all, v_all, m)
            att = att.transpose(1, 2)  # [B, T_q, H, Dh]
            o = 0
            for i in live:
                t = lens[i]
                layer = layers[i]
                a_i = att[:, o:o + t].reshape(b, t, h * dh)
                o += t
                x = gated_residual(xs[i], layer.self_attn.o_proj(a_i), gates[i])
                y, g2 = layer.post_attention_layernorm(x, inputs[i].cond)
                xs[i] = gated_residual(x, layer.mlp(y), g2)
        hidden = []
        for i, s in enumerate(inputs):
            st = self.streams[s.stream]
            hidden.append(st.norm(xs[i], s.cond)[0] if st.norm is not None else None)
        kv = KVCache(out_kv, new_blocks, new_valid, start + nv.sum(1))
        return hidden, kv


# --------------------------------------------------------------------------- policy

PREFIX_BLOCK = 0
WORLD_BLOCK = 1
BACKBONE, ACTION_EXPERT, WORLD_EXPERT = 0, 1, 2


def sincos_time_embedding(rho: torch.Tensor, dim: int, min_period=4e-3, max_period=4.0) -> torch.Tensor:
    """[sin(2 pi rho / p_i) | cos(2 pi rho / p_i)], periods geometric from min to max (openpi)."""
    half = dim // 2
    freqs = []
    for i in range(half):
        frac = i / (half - 1) if half > 1 else 0.0
        freqs.append(2.0 * math.pi / (min_period * (max_period / min_period) ** frac))
    f = torch.tensor(freqs, dtype=torch.float32, device=rho.device)
    a = rho.to(torch.float32).unsqueeze(1) * f
    return torch.cat([a.sin(), a.cos()], -1)


class Policy(nn.Module):
    def __init__(self, cfg: PolicyCfg):
        super().__init__()
        self.cfg = cfg
        wb, wa = cfg.backbone.width, cfg.action_expert.width
        language_model = StreamModel(cfg.backbone, None, output_used=False)
        language_model.embed_tokens = nn.Embedding(cfg.vocab_size, wb)
        pwe = Node(
            paligemma=Node(
                model=Node(
                    vision_tower=Node(vision_model=VisionModel(cfg.vision)),
                    multi_modal_projector=Node(linear=nn.Linear(cfg.vision.width, wb)),
                    language_model=language_model,
                )
            ),
            # pi0.5 action expert: adaRMS conditioned on the time MLP, in every norm.
            gemma_expert=Node(model=StreamModel(cfg.action_expert, wa, output_used=True)),
        )
        streams = [language_model, pwe.gemma_expert.model]
        if cfg.world is not None:
            w = cfg.world
            pwe.world_expert = Node(model=StreamModel(w.expert, None, output_used=True))
            streams.append(pwe.world_expert.model)
            # Eq. expert_inputs: the transition queries start at zero.
            self.world_queries = nn.Parameter(torch.zeros(w.tokens, w.expert.width))
            self.latent_head = nn.ModuleList(Mlp(w.expert.width, w.expert.width, w.latent_dim) for _ in range(w.latent_views))
        self.paligemma_with_expert = pwe
        self.action_in_proj = nn.Linear(cfg.action_dim, wa)
        self.action_out_proj = nn.Linear(wa, cfg.action_dim)
        self.time_mlp_in = nn.Linear(wa, wa)
        self.time_mlp_out = nn.Linear(wa, wa)
        self.state_proj = nn.Linear(cfg.state_dim, wa)
        self.transformer = JointTransformer(streams, cfg.rope_theta)  # holds references only

    @property
    def has_world(self) -> bool:
        return self.cfg.world is not None

    def action_block(self) -> int:
        return WORLD_BLOCK + 1 if self.has_world else 1

    def reset_parameters(self, seed: int = 0):
        """Random weights like train.rs::seeded_init: matrices U(+-1/sqrt(fan_in)), embeddings
        N(0, 0.02), biases and world queries 0, norm weights at their constant init."""
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for name, p in sorted(self.named_parameters()):
                if p.dim() >= 2:
                    if name.endswith("world_queries"):
                        p.zero_()
                    elif "embed_tokens" in name or "position_embedding" in name:
                        p.copy_(torch.randn(p.shape, generator=g) * 0.02)
                    else:
                        bound = 1.0 / math.sqrt(max(1, p[0].numel()))
                        p.copy_((torch.rand(p.shape, generator=g) * 2 - 1) * bound)
                elif name.endswith(".bias"):
                    p.zero_()
                elif isinstance(self.get_submodule(name.rsplit(".", 1)[0]), nn.LayerNorm):
                    p.fill_(1.0)
                else:
                    p.zero_()  # Gemma RMSNorm weight (applied as 1 + w)

    # -- token embedding ----------------------------------------------------------------------

    def embed_prefix(self, images, text, text_valid) -> StreamTokens:
        """Image tokens of every view, then the instruction (embedding * sqrt(width))."""
        c = self.cfg
        m = self.paligemma_with_expert.paligemma.model
        b, v = images.shape[:2]
        img = m.vision_tower.vision_model(images.flatten(0, 1))  # [B*V, n, wv]
        img = m.multi_modal_projector.linear(img).reshape(b, -1, c.backbone.width)
        txt = m.language_model.embed_tokens(text) * math.sqrt(c.backbone.width)
        valid = torch.cat([torch.ones(b, img.shape[1], dtype=torch.bool, device=images.device), text_valid.bool()], 1)
        return StreamTokens(BACKBONE, torch.cat([img, txt], 1), PREFIX_BLOCK, valid, None)

    def embed_world(self, b: int) -> Optional[StreamTokens]:
        if not self.has_world:
            return None
        return StreamTokens(WORLD_EXPERT, self.world_queries.unsqueeze(0).expand(b, -1, -1), WORLD_BLOCK)

    def embed_suffix(self, state, x, rho) -> StreamTokens:
        """[state_proj(state), action_in_proj(x_1..K)]; the condition of every adaRMS norm is
        silu(time_mlp_out(silu(time_mlp_in(sincos(rho))))) (note the final silu)."""
        wa = self.cfg.action_expert.width
        temb = sincos_time_embedding(rho, wa)
        cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(temb))))
        tokens = torch.cat([self.state_proj(state).unsqueeze(1), self.action_in_proj(x)], 1)
        return StreamTokens(ACTION_EXPERT, tokens, self.action_block(), None, cond)

    def head(self, h):
        return self.action_out_proj(h[:, -self.cfg.chunk:])

    def latent(self, z):  # h_lat: Z_tr [B, N_w, w] -> [B, V, N_v, d]
        return torch.stack([hd(z) for hd in self.latent_head], 1)

    # -- training forward -----------------------------------------------------------------------

    def forward_full(self, obs, x, rho):
        """One joint forward of prefix, world tokens (UniMPA) and action block."""
        inputs = [self.embed_prefix(obs["images"], obs["text"], obs["text_valid"])]
        w = self.embed_world(x.shape[0])
        if w is not None:
            inputs.append(w)
        inputs.append(self.embed_suffix(obs["state"], x, rho))
        hidden, _ = self.transformer.forward(inputs)
        z = hidden[1] if len(inputs) == 3 else None
        return self.head(hidden[-1]), z

    def unimpa_terms(self, obs, actions, noise, rho, future=None):
        """L_act = mean (v(x_rho) - (eps - A))^2 with x_rho = rho eps + (1 - rho) A;
        L_lat = mean (h_lat(Z_tr) - future)^2 (targets detached)."""
        r = rho.view(-1, 1, 1)
        x = noise * r + actions * (1.0 - r)
        v, z = self.forward_full(obs, x, rho)
        l_act = (v - (noise - actions)).square().mean()
        l_lat = None
        if future is not None and z is not None:
            l_lat = (self.latent(z) - future.detach()).square().mean()
        return l_act, l_lat

    # -- inference (cached) -----------------------------------------------------------------------

    def prefix_cache(self, obs) -> KVCache:
        return self.transformer.forward([self.embed_prefix(obs["images"], obs["text"], obs["text_valid"])])[1]

    def world_step(self, prefix: KVCache):
        """The World Expert once on the prefix cache: Z_tr and prefix + world K/V."""
        w = self.embed_world(prefix.valid.shape[0])
        if w is None:
            return None, prefix
        hidden, kv = self.transformer.forward([w], prefix)
        return hidden[0], prefix.concat(kv)

    def plan_cache(self, obs) -> KVCache:
        return self.world_step(self.prefix_cache(obs))[1]

    def velocity(self, cache, state, x, rho):
        """Only the action block is computed; it reads the cached prefix (+ world) K/V."""
        hidden, _ = self.transformer.forward([self.embed_suffix(state, x, rho)], cache)
        return self.head(hidden[0])

    def euler(self, noise, velocity):
        n = self.cfg.denoise_steps
        dt = 1.0 / n
        x = noise
        for i in range(n):
            rho = torch.full((noise.shape[0],), 1.0 - i * dt, dtype=torch.float32, device=noise.device)
            x = x - velocity(x, rho) * dt
        return x

    def sample(self, cache, state, noise):
        return self.euler(noise, lambda x, rho: self.velocity(cache, state, x, rho))

    def sample_uncached(self, obs, noise):
        return self.euler(noise, lambda x, rho: self.forward_full(obs, x, rho)[0])


# --------------------------------------------------------------------------- I/O helpers


def load_safetensors(path: str) -> dict:
    from safetensors.torch import load_file

    return load_file(path)


def load_weights(policy: Policy, path: str):
    sd = load_safetensors(path)
    # A checkpoint of the `-pix` configs also carries the pixel head, which this model lacks.
    dropped = sorted(k for k in sd if k.startswith("pixel_head."))
    for k in dropped:
        del sd[k]
    policy.load_state_dict({k: v.to(torch.float32) for k, v in sd.items()}, strict=True)
    return len(dropped)


def random_inputs(cfg: PolicyCfg, b: int, seed: int = 7) -> dict:
    """Synthetic inputs of the bench's shapes (cli/src/bench_model.rs::inputs): images
    N(0,1) clamped to [-1, 1], one instruction of 10 words (the rest padding), N(0,1) state,
    U(-1,1) actions / noise / future, rho U(0.05, 0.95)."""
    g = torch.Generator().manual_seed(seed)
    s, L = cfg.vision.image_size, cfg.max_text_tokens
    words = min(10, L)
    text = torch.zeros(b, L, dtype=torch.long)
    text[:, :words] = torch.randint(1, cfg.vocab_size, (words,), generator=g)
    valid = torch.zeros(b, L, dtype=torch.bool)
    valid[:, :words] = True

    def u(*shape, lo=-1.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(shape, generator=g)

    x = dict(
        images=torch.randn(b, cfg.views, 3, s, s, generator=g).clamp(-1, 1),
        text=text,
        text_valid=valid,
        state=torch.randn(b, cfg.state_dim, generator=g),
        actions=u(b, cfg.chunk, cfg.action_dim),
        noise=u(b, cfg.chunk, cfg.action_dim),
        rho=u(b, lo=0.05, hi=0.95),
    )
    if cfg.world is not None:
        w = cfg.world
        x["future"] = u(b, w.latent_views, w.latent_tokens, w.latent_dim)
    return x


def obs_of(x: dict, rows: Optional[slice] = None) -> dict:
    sel = (lambda t: t[rows]) if rows is not None else (lambda t: t)
    return {k: sel(x[k]) for k in ("images", "text", "text_valid", "state")}


def param_count(policy: Policy) -> int:
    return sum(p.numel() for p in policy.parameters())


def grad_norm(policy: Policy) -> float:
    """Global L2 norm of all gradients, f64 accumulation (train.rs::AdamW::grad_norm)."""
    sq = sum(float(p.grad.double().square().sum()) for p in policy.parameters() if p.grad is not None)
    return math.sqrt(sq)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def total_loss(l_act, l_lat):
    return l_act if l_lat is None else l_act + l_lat


# --------------------------------------------------------------------------- parity


def run_parity(policy: Policy, d: str) -> bool:
    with open(os.path.join(d, "expected.json")) as f:
        exp = json.load(f)
    cfg = policy.cfg
    if exp.get("preset") not in (cfg.preset,):
        print(f"parity: {d} was exported for preset {exp.get('preset')!r}, this model is {cfg.preset!r}", file=sys.stderr)
        return False
    n_pix = load_weights(policy, os.path.join(d, "weights.safetensors"))
    if n_pix:
        print(f"(ignored {n_pix} pixel_head.* weights)")
    x = load_safetensors(os.path.join(d, "inputs.safetensors"))
    x = {k: (v.to(torch.float32) if v.is_floating_point() else v) for k, v in x.items()}
    x["text"] = x["text"].long()
    x["text_valid"] = x["text_valid"].bool()

    policy.zero_grad(set_to_none=True)
    l_act, l_lat = policy.unimpa_terms(obs_of(x), x["actions"], x["noise"], x["rho"], x.get("future"))
    loss = total_loss(l_act, l_lat)
    loss.backward()
    gn = grad_norm(policy)
    with torch.inference_mode():
        one = obs_of(x, slice(0, 1))
        chunk0 = policy.sample(policy.plan_cache(one), one["state"], x["noise"][0:1]).flatten()
        # Cached sampler vs the full forward at every step: checks the K/V-cache bookkeeping.
        unc = policy.sample_uncached(one, x["noise"][0:1]).flatten()

    def rel(a, b):
        return abs(a - b) / max(abs(b), 1e-12)

    ok = True
    print(f"parity vs {d} (preset {cfg.preset}, batch {exp.get('batch')}, Rust fused kernels: {exp.get('fused_kernels')})")
    print("| quantity | PyTorch | Rust | rel. error |")
    print("|---|---|---|---|")
    rows = [("l_act", l_act.item(), exp["l_act"], None)]
    if exp.get("l_lat") is not None or l_lat is not None:
        rows.append(("l_lat", None if l_lat is None else l_lat.item(), exp.get("l_lat"), None))
    rows += [("loss", loss.item(), exp["loss"], 1e-3), ("grad_norm", gn, exp["grad_norm"], 1e-3)]
    for name, ours, theirs, tol in rows:
        if ours is None or theirs is None:
            print(f"| {name} | {ours} | {theirs} | mismatch |")
            ok = False
            continue
        e = rel(ours, theirs)
        bad = tol is not None and e > tol
        ok &= not bad
        print(f"| {name} | {ours:.7g} | {theirs:.7g} | {e:.2e}{' FAIL' if bad else ''} |")
    ref = torch.tensor(exp["chunk0"], dtype=torch.float32)
    if ref.shape != chunk0.shape:
        print(f"| chunk0 | shape {tuple(chunk0.shape)} | shape {tuple(ref.shape)} | FAIL |")
        return False
    e = float((chunk0 - ref).abs().max())
    bad = e > 1e-3
    ok &= not bad
    print(f"| chunk0 (max abs diff, {ref.numel()} values) | | | {e:.2e}{' FAIL' if bad else ''} |")
    print(f"(cached vs uncached sampler here: max abs diff {float((chunk0 - unc).abs().max()):.2e})")
    print("parity: PASS" if ok else "parity: FAIL (tolerance: loss and grad_norm 1e-3 relative, chunk0 1e-3 absolute)")
    return ok


# --------------------------------------------------------------------------- timing


def make_adamw(policy: Policy, kind: str):
    """AdamW as train.rs: betas (0.9, 0.95), eps 1e-8, weight decay 1e-4 on matrices only."""
    decay = [p for p in policy.parameters() if p.dim() >= 2]
    rest = [p for p in policy.parameters() if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": 1e-4}, {"params": rest, "weight_decay": 0.0}]
    extra = {"fused": {"fused": True}, "foreach": {"foreach": True}, "loop": {"foreach": False}}[kind]
    return torch.optim.AdamW(groups, lr=1e-7, betas=(0.9, 0.95), eps=1e-8, **extra)


def time_train(policy: Policy, x: dict, reps: int, warmup: int, adamw: str):
    opt = make_adamw(policy, adamw)
    params = list(policy.parameters())
    obs = obs_of(x)
    runs = []
    for it in range(warmup + reps):
        t0 = time.perf_counter()
        l_act, l_lat = policy.unimpa_terms(obs, x["actions"], x["noise"], x["rho"], x.get("future"))
        loss = total_loss(l_act, l_lat)
        loss.item()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)  # fresh gradients each step, as candle's backward gives
        t3 = time.perf_counter()
        if it >= warmup:
            runs.append(((t3 - t0) * 1e3, (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3))
    return [statistics.median(r[i] for r in runs) for i in range(4)]


def time_infer(policy: Policy, x: dict, reps: int, warmup: int) -> float:
    obs, noise = obs_of(x), x["noise"]
    runs = []
    with torch.inference_mode():
        for it in range(warmup + reps):
            t0 = time.perf_counter()
            chunk = policy.sample(policy.plan_cache(obs), obs["state"], noise)
            chunk.flatten().tolist()
            if it >= warmup:
                runs.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(runs)


# --------------------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small", choices=sorted(BENCH_PRESETS), help="bench preset (small = unimpa-small, baseline-small = small)")
    ap.add_argument("--parity", metavar="DIR", help="check against `unimpa bench train-step --export DIR` and exit")
    ap.add_argument("--weights", metavar="FILE", help="time with these weights (safetensors, checkpoint names) instead of random ones")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (inter-op: 1)")
    ap.add_argument("--batch", type=int, default=32, help="train-step batch (inference is batch 1)")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--adamw", default="fused", choices=["fused", "foreach", "loop"], help="torch.optim.AdamW implementation")
    ap.add_argument("--attention", default="sdpa", choices=["sdpa", "math"], help="F.scaled_dot_product_attention or matmul-softmax-matmul")
    ap.add_argument(
        "--omp-wait-policy",
        default="passive",
        choices=["passive", "active"],
        help="OpenMP idle threads sleep (passive, robust on a shared machine) or spin (active, OpenMP's default)",
    )
    ap.add_argument("--json", metavar="FILE", help="write the timings (read by `unimpa bench ... --reference FILE`)")
    a = ap.parse_args(argv)

    global ATTENTION
    ATTENTION = a.attention
    torch.set_num_threads(a.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(0)
    cfg = model_preset(BENCH_PRESETS[a.preset])
    policy = Policy(cfg)
    policy.reset_parameters(seed=0)
    n = param_count(policy)
    print(f"preset {cfg.preset} ({n} params), torch {torch.__version__}, {a.threads} threads, attention {a.attention}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, {cpu_model()}")

    if a.parity:
        return 0 if run_parity(policy, a.parity) else 1

    if a.weights:
        load_weights(policy, a.weights)
    x_train = random_inputs(cfg, a.batch)
    x_infer = random_inputs(cfg, 1)
    step, fwd, bwd, opt = time_train(policy, x_train, a.reps, a.warmup, a.adamw)
    infer = time_infer(policy, x_infer, a.reps, a.warmup)
    print(f"| PyTorch {torch.__version__} eager f32 | ms (median of {a.reps}) | per second |")
    print("|---|---|---|")
    print(f"| train step, batch {a.batch} (fwd / bwd / AdamW {fwd:.1f} / {bwd:.1f} / {opt:.1f}) | {step:.1f} | {a.batch * 1e3 / step:.1f} samples |")
    print(f"| inference, one plan at batch 1 ({cfg.denoise_steps} Euler steps) | {infer:.1f} | {1e3 / infer:.1f} plans |")
    if a.json:
        doc = {
            "preset": cfg.preset,
            "params": n,
            "batch": a.batch,
            "threads": a.threads,
            "torch": torch.__version__,
            "adamw": a.adamw,
            "attention": a.attention,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "").lower(),
            "reps": a.reps,
            "train_step_ms": step,
            "train_fwd_ms": fwd,
            "train_bwd_ms": bwd,
            "train_opt_ms": opt,
            "infer_ms": infer,
            "cpu": cpu_model(),
        }
        with open(a.json, "w") as f:
            json.dump(doc, f, indent=2)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
