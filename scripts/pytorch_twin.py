#!/usr/bin/env python3
"""PyTorch twin of the `cpu` preset network (`Preset::Cpu.model(T, K=5, depth=false)`), the
yardstick for burn's training speed and policy latency on this CPU.

It mirrors agent/src/learn/model/*.rs layer for layer: the ResNet-18-layout backbone at width 16
(BatchNorm, 7x7/2 stem, 3x3/2 max pool, 4 stages of 2 basic blocks, strides 1-2-2-2, 64 px ->
a 2 x 2 map of 128 channels), the 1x1 projection to d = 128, the hybrid temporal-spatial sine
table (posemb.rs), post-norm DETR/ACT layers with positions added to the queries and keys of
every attention (transformer.rs; 8 heads, FF 512, dropout 0.1), 4 encoder layers, 1 decoder
layer over K learned queries, the CVAE encoder (cvae.rs; 4 layers over [CLS, tip, K actions]
with the padded actions masked, latent 32), the head to K x 3, loss = masked L1 + 10 x KL
(loss.rs) and AdamW (lr 1e-4, weight decay 1e-4, burn's betas and epsilon).

    bash scripts/setup-pytorch.sh
    .venv-torch/bin/python scripts/pytorch_twin.py train  --T 1,5,15 --steps 20 --warmup 3 [--json]
    .venv-torch/bin/python scripts/pytorch_twin.py policy --T 1,5,15 [--steps 50 --warmup 1] [--json]
    .venv-torch/bin/python scripts/pytorch_twin.py params --T 1,5,15 [--json]

Training batches are 16 independent random windows of T frames each: B * T distinct frames go
through the backbone (the Rust bench's "naive" batching; no frame sharing). The frames are random
uint8 64 x 64 RGB images scaled as push_rgb does (ImageNet mean and std); no augmentation.
The timed loop includes building each batch (sampling windows, gathering and scaling frames),
the forward and backward passes, the optimizer step and reading the loss, as `mact bench` does.

The policy encodes one new frame per step (the older frames' backbone features are cached),
pads a short history with the first frame, and runs the transformer over T frames' tokens with
z = 0, in eval mode under torch.inference_mode(), then the temporal ensemble (alpha 0.1).

`params` (and every mode) prints the parameter counts, and the count burn's `num_params()`
gives for the Rust model, computed here from the Rust module tree without torch (see
`rust_param_count`); the script checks that the torch model's trainable count equals the Rust
model's.
"""

import argparse
import collections
import json
import math
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# ---------------------------------------------------------------------------------------------
# Sizes of `Preset::Cpu.model(T, 5, false)` (agent/src/learn/config.rs and the config defaults in
# agent/src/learn/model/mod.rs).

IMAGE = 64
WIDTH = 16
STAGES = 4
BLOCKS = 2
D = 128
HEADS = 8
D_FF = 512
ENC_LAYERS = 4
DEC_LAYERS = 1
CVAE_LAYERS = 4
LATENT = 32
DROPOUT = 0.1
K = 5
BATCH = 16
LR = 1e-4
WEIGHT_DECAY = 1e-4
KL_WEIGHT = 10.0
# burn's AdamWConfig defaults (beta_1, beta_2, epsilon).
BETAS = (0.9, 0.999)
EPS = 1e-5
# burn's BatchNormConfig defaults.
BN_EPS = 1e-5
BN_MOMENTUM = 0.1

RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)

# ---------------------------------------------------------------------------------------------
# Positional tables (posemb.rs), built in float64 and stored as float32 like the Rust.


def sinusoid_table(length, d):
    """eq. 2: T(t, 2i) = sin(t / 10000^(2i/d)), T(t, 2i+1) = cos(..); [length, d]."""
    t = np.arange(length, dtype=np.float64)[:, None]
    j = np.arange(d)
    angle = t / np.power(10000.0, 2.0 * (j // 2) / d)[None, :]
    return np.where(j % 2 == 0, np.sin(angle), np.cos(angle)).astype(np.float32)


def spatial_table(h, w, d):
    """DETR's 2-D sine table, [h * w, d]: first d/2 channels the row (r + 1), the rest the column."""
    half = d // 2
    j = np.arange(half)
    freq = np.power(10000.0, 2.0 * (j // 2) / half)
    table = np.zeros((h * w, d), dtype=np.float64)
    for r in range(h):
        for c in range(w):
            y, x = (r + 1) / freq, (c + 1) / freq
            even = j % 2 == 0
            table[r * w + c, :half] = np.where(even, np.sin(y), np.cos(y))
            table[r * w + c, half:] = np.where(even, np.sin(x), np.cos(x))
    return table.astype(np.float32)


def hybrid_table(frames, h, w, d, temporal=True):
    """Token t * h * w + cell gets spatial[cell] + temporal[t]; [frames * h * w, d]."""
    spatial = spatial_table(h, w, d)
    time_ = sinusoid_table(frames, d)
    out = np.zeros((frames * h * w, d), dtype=np.float32)
    for t in range(frames):
        for cell in range(h * w):
            out[t * h * w + cell] = spatial[cell] + (time_[t] if temporal else 0.0)
    return out


# ---------------------------------------------------------------------------------------------
# Backbone (resnet.rs).


def conv(c_in, c_out, kernel, stride):
    return nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False)


def norm(channels):
    return nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


class BasicBlock(nn.Module):
    """conv-norm-relu-conv-norm plus a (projected) shortcut, then relu."""

    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = conv(c_in, c_out, 3, stride)
        self.norm1 = norm(c_out)
        self.conv2 = conv(c_out, c_out, 3, 1)
        self.norm2 = norm(c_out)
        project = stride != 1 or c_in != c_out
        self.down = conv(c_in, c_out, 1, stride) if project else None
        self.down_norm = norm(c_out) if project else None

    def forward(self, x):
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        shortcut = self.down_norm(self.down(x)) if self.down is not None else x
        return F.relu(y + shortcut)


class ResNet(nn.Module):
    def __init__(self, width=WIDTH, stages=STAGES, blocks=BLOCKS):
        super().__init__()
        self.stem = conv(3, width, 7, 2)
        self.stem_norm = norm(width)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        layers, c_in = [], width
        for stage in range(stages):
            c_out = width << stage
            for b in range(blocks):
                stride = 2 if (b == 0 and stage > 0) else 1
                layers.append(BasicBlock(c_in, c_out, stride))
                c_in = c_out
        self.blocks = nn.Sequential(*layers)
        self.out_channels = width << (stages - 1)

    def forward(self, x):
        return self.blocks(self.pool(F.relu(self.stem_norm(self.stem(x)))))


def out_side(image, stages=STAGES):
    s = -(-(-(-image // 2)) // 2)  # stem conv and pool, each ceil(/2)
    for _ in range(1, stages):
        s = -(-s // 2)
    return s


# ---------------------------------------------------------------------------------------------
# Transformer layers (transformer.rs): post-norm, ReLU, positions added to q and k of every
# attention. Attention is torch's nn.MultiheadAttention (4 d x d projections with biases, like
# burn's MultiHeadAttention; dropout on the attention weights) unless --explicit-attention,
# which spells out burn's op sequence (separate q/k/v linears, matmul, softmax, dropout, matmul).


class ExplicitAttention(nn.Module):
    def __init__(self, d, heads, dropout):
        super().__init__()
        self.heads, self.d_k = heads, d // heads
        self.query = nn.Linear(d, d)
        self.key = nn.Linear(d, d)
        self.value = nn.Linear(d, d)
        self.output = nn.Linear(d, d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, q, k, v, key_padding_mask=None):
        b, lq, d = q.shape
        lk = k.shape[1]
        q = self.query(q).reshape(b, lq, self.heads, self.d_k).transpose(1, 2)
        k = self.key(k).reshape(b, lk, self.heads, self.d_k).transpose(1, 2)
        v = self.value(v).reshape(b, lk, self.heads, self.d_k).transpose(1, 2)
        scores = q.matmul(k.transpose(-1, -2)) / math.sqrt(self.d_k)
        if key_padding_mask is not None:
            scores = scores.masked_fill(key_padding_mask[:, None, None, :], -1.0e4)
        w = self.dropout(torch.softmax(scores, dim=-1))
        ctx = w.matmul(v).transpose(1, 2).reshape(b, lq, d)
        return self.output(ctx)


class TorchAttention(nn.Module):
    def __init__(self, d, heads, dropout):
        super().__init__()
        self.mha = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)

    def forward(self, q, k, v, key_padding_mask=None):
        return self.mha(q, k, v, key_padding_mask=key_padding_mask, need_weights=False)[0]


ATTENTION = TorchAttention


class FeedForward(nn.Module):
    def __init__(self, d, d_ff, dropout):
        super().__init__()
        self.linear1 = nn.Linear(d, d_ff)
        self.linear2 = nn.Linear(d_ff, d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return self.linear2(self.dropout(F.relu(self.linear1(x))))


class EncoderLayer(nn.Module):
    def __init__(self, d=D, heads=HEADS, d_ff=D_FF, dropout=DROPOUT):
        super().__init__()
        self.attn = ATTENTION(d, heads, dropout)
        self.ff = FeedForward(d, d_ff, dropout)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, pos, pad=None):
        qk = x + pos
        x = self.norm1(x + self.dropout(self.attn(qk, qk, x, key_padding_mask=pad)))
        return self.norm2(x + self.dropout(self.ff(x)))


class DecoderLayer(nn.Module):
    def __init__(self, d=D, heads=HEADS, d_ff=D_FF, dropout=DROPOUT):
        super().__init__()
        self.self_attn = ATTENTION(d, heads, dropout)
        self.cross_attn = ATTENTION(d, heads, dropout)
        self.ff = FeedForward(d, d_ff, dropout)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, tgt, query_pos, memory, memory_pos):
        qk = tgt + query_pos
        tgt = self.norm1(tgt + self.dropout(self.self_attn(qk, qk, tgt)))
        a = self.cross_attn(tgt + query_pos, memory + memory_pos, memory)
        tgt = self.norm2(tgt + self.dropout(a))
        return self.norm3(tgt + self.dropout(self.ff(tgt)))


# ---------------------------------------------------------------------------------------------
# CVAE encoder (cvae.rs).


class CvaeEncoder(nn.Module):
    def __init__(self, layers=CVAE_LAYERS, chunk=K, latent=LATENT, d=D):
        super().__init__()
        self.cls = nn.Embedding(1, d)
        self.state_proj = nn.Linear(3, d)
        self.action_proj = nn.Linear(3, d)
        self.layers = nn.ModuleList(EncoderLayer() for _ in range(layers))
        self.latent_head = nn.Linear(d, 2 * latent)
        # A constant (burn: a Param with require_grad false).
        self.register_buffer("pos", torch.from_numpy(sinusoid_table(2 + chunk, d))[None])
        self.latent = latent

    def forward(self, state, actions, pad):
        b = actions.shape[0]
        cls = self.cls.weight[None].expand(b, -1, -1)
        x = torch.cat([cls, self.state_proj(state)[:, None], self.action_proj(actions)], 1)
        keep = torch.zeros(b, 2, dtype=torch.bool, device=pad.device)  # CLS and tip: never padding
        pad = torch.cat([keep, pad], 1)
        for layer in self.layers:
            x = layer(x, self.pos, pad)
        out = self.latent_head(x[:, 0])
        return out[:, : self.latent], out[:, self.latent :]


def kl_divergence(mu, logvar):
    return ((logvar + 1.0 - mu.pow(2) - logvar.exp()) * -0.5).sum(1).mean()


# ---------------------------------------------------------------------------------------------
# MACT (mod.rs).


class Mact(nn.Module):
    def __init__(self, history, chunk=K):
        super().__init__()
        self.history = history
        self.rgb_backbone = ResNet()
        self.rgb_proj = nn.Conv2d(self.rgb_backbone.out_channels, D, 1)  # bias, like burn's default
        self.state_proj = nn.Linear(3, D)
        self.latent_proj = nn.Linear(LATENT, D)
        self.extra_pos = nn.Embedding(2, D)
        self.encoder = nn.ModuleList(EncoderLayer() for _ in range(ENC_LAYERS))
        self.queries = nn.Embedding(chunk, D)
        self.decoder = nn.ModuleList(DecoderLayer() for _ in range(DEC_LAYERS))
        self.decoder_norm = nn.LayerNorm(D)
        self.head = nn.Linear(D, 3)
        self.cvae = CvaeEncoder(chunk=chunk)
        side = out_side(IMAGE)
        self.cells = side * side
        table = hybrid_table(history, side, side, D, True)
        self.register_buffer("image_pos", torch.from_numpy(table)[None])  # never trained

    def encode_frames(self, rgb):
        """[N, 3, S, S] -> [N, h * w, d]."""
        f = self.rgb_proj(self.rgb_backbone(rgb))
        n, d, h, w = f.shape
        return f.reshape(n, d, h * w).transpose(1, 2)

    def posterior(self, state, actions, pad):
        return self.cvae(state, actions, pad)

    def decode(self, image_tokens, state, z):
        b, _, d = image_tokens.shape
        latent = self.latent_proj(z)[:, None]
        proprio = self.state_proj(state)[:, None]
        memory = torch.cat([latent, proprio, image_tokens], 1)
        pos = torch.cat([self.extra_pos.weight[None], self.image_pos], 1)
        for layer in self.encoder:
            memory = layer(memory, pos)
        query_pos = self.queries.weight[None]
        tgt = torch.zeros(b, query_pos.shape[1], d, device=memory.device)
        for layer in self.decoder:
            tgt = layer(tgt, query_pos, memory, pos)
        return self.head(self.decoder_norm(tgt))


def masked_l1(pred, target, mask):
    return ((pred - target).abs() * mask).sum() / (mask.sum() * 3.0)


def loss(model, batch):
    rgb, state, actions, pad, mask = batch
    b = state.shape[0]
    feats = model.encode_frames(rgb)  # [B * T, cells, d], window-major, oldest first
    windows = feats.reshape(b, -1, feats.shape[-1])  # [B, T * cells, d]
    mu, logvar = model.posterior(state, actions, pad)
    z = mu + (logvar * 0.5).exp() * torch.randn_like(mu)
    pred = model.decode(windows, state, z)
    l1 = masked_l1(pred, actions, mask)
    kl = kl_divergence(mu, logvar)
    return l1 + kl * KL_WEIGHT, l1, kl


# ---------------------------------------------------------------------------------------------
# Parameter counts.


def rust_param_count(history, chunk=K):
    """What burn's `Mact::num_params()` gives for `Preset::Cpu.model(history, chunk, false)`,
    computed from the Rust module tree (no torch). burn counts every `Param<Tensor>` (trainable
    or not: `image_pos` and the CVAE's `pos` are Params with require_grad false) and every
    `RunningState<Tensor>` (BatchNorm's running mean and variance): burn_core's
    `Module::num_params` visits each float tensor the module visits, and `RunningState::visit`
    calls `visit_float`. Returns (trainable, constant tables, BatchNorm running stats, total)."""
    bn = 0  # BatchNorm channels (gamma + beta trainable, mean + var running)

    def conv_p(ci, co, k, bias=False):
        return ci * co * k * k + (co if bias else 0)

    backbone = conv_p(3, WIDTH, 7)
    bn += WIDTH
    c_in = WIDTH
    for stage in range(STAGES):
        c_out = WIDTH << stage
        for b in range(BLOCKS):
            stride = 2 if (b == 0 and stage > 0) else 1
            backbone += conv_p(c_in, c_out, 3) + conv_p(c_out, c_out, 3)
            bn += 2 * c_out
            if stride != 1 or c_in != c_out:
                backbone += conv_p(c_in, c_out, 1)
                bn += c_out
            c_in = c_out
    backbone += 2 * bn

    def linear(i, o):
        return i * o + o

    mha = 4 * linear(D, D)
    ff = linear(D, D_FF) + linear(D_FF, D)
    ln = 2 * D
    enc = mha + ff + 2 * ln
    dec = 2 * mha + ff + 3 * ln
    cvae = D + linear(3, D) + linear(3, D) + CVAE_LAYERS * enc + linear(D, 2 * LATENT)
    trainable = (
        backbone
        + conv_p(WIDTH << (STAGES - 1), D, 1, bias=True)  # rgb_proj
        + linear(3, D)  # state_proj
        + linear(LATENT, D)  # latent_proj
        + 2 * D  # extra_pos
        + ENC_LAYERS * enc
        + chunk * D  # queries
        + DEC_LAYERS * dec
        + ln  # decoder_norm
        + linear(D, 3)  # head
        + cvae
    )
    side = out_side(IMAGE)
    constants = history * side * side * D + (2 + chunk) * D
    running = 2 * bn
    return trainable, constants, running, trainable + constants + running


def torch_param_counts(model):
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    constants = model.image_pos.numel() + model.cvae.pos.numel()
    running = sum(
        m.running_mean.numel() + m.running_var.numel() for m in model.modules() if isinstance(m, nn.BatchNorm2d)
    )
    return trainable, constants, running


def report_params(history, model, as_json):
    t_tr, t_const, t_run = torch_param_counts(model)
    r_tr, r_const, r_run, r_total = rust_param_count(history)
    if (t_tr, t_const, t_run) != (r_tr, r_const, r_run):
        sys.exit(f"twin differs from the Rust model at T={history}: torch {(t_tr, t_const, t_run)}, rust {(r_tr, r_const, r_run)}")
    if as_json:
        print(json.dumps({
            "what": "params", "history": history, "trainable": t_tr, "constant_tables": t_const,
            "batchnorm_running": t_run, "burn_num_params": r_total,
        }), flush=True)
    else:
        print(f"params T={history:<2} trainable {t_tr:,} (torch = Rust); constants {t_const:,} (pos tables); "
              f"BatchNorm running stats {t_run:,}; burn num_params() = {r_total:,}", flush=True)


# ---------------------------------------------------------------------------------------------
# Synthetic data like `FrameStore::synthetic(64, 20, 150, 1)` with `unit_norm()` (bench.rs).

EPISODES, EP_LEN = 20, 150
STATE_STD, OFFSET_STD = 0.05, 0.01


class Store:
    def __init__(self, seed=1):
        rng = np.random.default_rng(seed)
        self.rgb = torch.from_numpy(rng.integers(0, 256, (EPISODES, EP_LEN, IMAGE, IMAGE, 3), dtype=np.uint8))
        t = np.arange(EP_LEN, dtype=np.float32)
        self.state = np.stack([t * 0.005, np.full_like(t, 0.01), np.full_like(t, 0.05)], 1)
        self.action = np.stack([(t + 1) * 0.005, np.full_like(t, 0.012), np.full_like(t, 0.049)], 1)
        self.mean = torch.tensor(RGB_MEAN).view(1, 3, 1, 1)
        self.std = torch.tensor(RGB_STD).view(1, 3, 1, 1)

    def scale(self, hwc_u8):
        """push_rgb: [N, S, S, 3] u8 -> [N, 3, S, S] float, (x / 255 - mean) / std."""
        x = hwc_u8.permute(0, 3, 1, 2).float().div_(255.0)
        return ((x - self.mean) / self.std).contiguous()

    def batch(self, history, rng):
        """BATCH independent random windows: B * T distinct frames, oldest first per window."""
        e = rng.integers(0, EPISODES, BATCH)
        t = rng.integers(0, EP_LEN, BATCH)
        j = np.arange(history)
        frame_t = np.maximum(t[:, None] + j[None, :] + 1 - history, 0)  # before the start: frame 0
        frames = self.rgb[torch.from_numpy(np.repeat(e, history)), torch.from_numpy(frame_t.reshape(-1))]
        rgb = self.scale(frames)
        steps = t[:, None] + np.arange(K)[None, :]
        pad = steps >= EP_LEN
        target = self.action[np.minimum(steps, EP_LEN - 1)]  # [B, K, 3]
        tip = self.state[t]  # [B, 3]
        actions = (target - tip[:, None, :]) / OFFSET_STD
        state = tip / STATE_STD
        mask = (~pad).astype(np.float32)[:, :, None]
        return (
            rgb,
            torch.from_numpy(state.astype(np.float32)),
            torch.from_numpy(actions.astype(np.float32)),
            torch.from_numpy(pad),
            torch.from_numpy(mask),
        )


# ---------------------------------------------------------------------------------------------
# Modes.


def train_rate(history, steps, warmup, as_json, store):
    torch.manual_seed(0)
    model = Mact(history)
    report_params(history, model, as_json)
    model.train()
    optim = torch.optim.AdamW(model.parameters(), lr=LR, betas=BETAS, eps=EPS, weight_decay=WEIGHT_DECAY)
    rng = np.random.default_rng(2)
    windows, start, cpu_start = 0, time.perf_counter(), time.process_time()
    for i in range(warmup + steps):
        if i == warmup:
            windows, start, cpu_start = 0, time.perf_counter(), time.process_time()
        batch = store.batch(history, rng)
        total, l1, kl = loss(model, batch)
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        l1.item(), kl.item()  # the Rust step reads both back
        windows += BATCH
    secs = time.perf_counter() - start
    cores = (time.process_time() - cpu_start) / secs  # user + system CPU seconds of the process
    rate = windows / secs
    if as_json:
        print(json.dumps({"what": "train", "history": history, "batching": "naive", "samples_per_s": rate,
                          "frames_per_batch": BATCH * history, "steps": steps, "warmup": warmup,
                          "cores": cores}), flush=True)
    else:
        print(f"train  T={history:<2} naive   {rate:7.1f} samples/s  ({BATCH * history} frames/batch through "
              f"the backbone; {steps} steps after {warmup} warm-up, {secs:.1f} s, {cores:.2f} cores busy)",
              flush=True)
    return rate


def ensemble_weights(n, alpha):
    raw = [math.exp(-alpha * i) for i in range(n)]
    s = sum(raw)
    return [w / s for w in raw]


class Policy:
    """policy.rs: one frame through the backbone per step, features of the last T cached."""

    def __init__(self, model, store, alpha=0.1):
        self.model, self.store, self.alpha = model, store, alpha
        self.history = collections.deque()
        self.chunks = collections.deque()
        self.step = 0

    def act(self, rgb_u8, position):
        m = self.model
        feat = m.encode_frames(self.store.scale(rgb_u8[None]))  # [1, cells, d]
        self.history.append(feat)
        while len(self.history) > m.history:
            self.history.popleft()
        frames = [self.history[0]] * (m.history - len(self.history)) + list(self.history)
        tokens = torch.cat(frames, 1)
        state = torch.tensor([[p / STATE_STD for p in position]])
        z = torch.zeros(1, LATENT)
        pred = m.decode(tokens, state, z)[0].numpy()
        chunk = [tuple(position[i] + o[i] * OFFSET_STD for i in range(3)) for o in pred]
        self.chunks.append((self.step, chunk))
        while self.chunks and self.chunks[0][0] + K <= self.step:
            self.chunks.popleft()
        weights = ensemble_weights(len(self.chunks), self.alpha)
        a = [0.0, 0.0, 0.0]
        for (t, c), w in zip(self.chunks, weights):
            for i in range(3):
                a[i] += w * c[self.step - t][i]
        self.step += 1
        return a


def policy_latency(history, steps, warmup, as_json, store):
    torch.manual_seed(0)
    model = Mact(history)
    report_params(history, model, as_json)
    model.eval()
    policy = Policy(model, store)
    rng = np.random.default_rng(3)
    frame = torch.from_numpy(rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8))
    position = [0.0, 0.0, 0.05]
    with torch.inference_mode():
        for _ in range(warmup):
            policy.act(frame, position)
        start = time.perf_counter()
        for _ in range(steps):
            policy.act(frame, position)
        ms = (time.perf_counter() - start) * 1000.0 / steps
    if as_json:
        print(json.dumps({"what": "policy", "history": history, "ms_per_step": ms, "steps": steps,
                          "warmup": warmup}), flush=True)
    else:
        print(f"policy T={history:<2} {ms:7.2f} ms/step  ({steps} steps after {warmup} warm-up)", flush=True)
    return ms


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["train", "policy", "params"])
    p.add_argument("--T", default="1,5,15", help="comma-separated history lengths")
    p.add_argument("--steps", type=int, default=None, help="measured steps (train: 8, policy: 50)")
    p.add_argument("--warmup", type=int, default=1, help="unmeasured steps first")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (this machine: 2 cores)")
    p.add_argument("--explicit-attention", action="store_true",
                   help="burn's attention op sequence instead of nn.MultiheadAttention")
    p.add_argument("--json", action="store_true", help="one JSON object per measurement")
    a = p.parse_args()
    global ATTENTION
    if a.explicit_attention:
        ATTENTION = ExplicitAttention
    torch.set_num_threads(a.threads)
    histories = [int(x) for x in a.T.split(",") if x]
    if not a.json:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
              f"attention: {'explicit' if a.explicit_attention else 'nn.MultiheadAttention'}", flush=True)
    store = Store() if a.mode != "params" else None
    for h in histories:
        if a.mode == "params":
            report_params(h, Mact(h), a.json)
        elif a.mode == "train":
            train_rate(h, a.steps if a.steps is not None else 8, a.warmup, a.json, store)
        else:
            policy_latency(h, a.steps if a.steps is not None else 50, a.warmup, a.json, store)


if __name__ == "__main__":
    main()
