"""The PyTorch peer of `cargo bench --bench policy` (issue 6), for measuring side by side.

The same network as `configs/model/cpu.toml` with `voxel_skip = 0` (src/model/perceiver.rs):
a 32^3 grid of 10 channels in patches of 4 (512 tokens: 32 features from the patch, 32 from the
proprio), 77 language tokens of 384 projected to 64, learned + fixed positions, 128 latents x 128,
one cross-attention block and 4 self-attention blocks (pre-norm, 4 heads of 32, GEGLU x4),
a decoder cross-attention from the 512 tokens to the latents, per-voxel translation logits from
[decoded, patch token], and rotation / gripper / collision heads from max-pooled features;
cross-entropy per head; batch 4; forward + backward + AdamW.

Run (nothing here is part of the build or the tests):
    python3 -m venv /tmp/tv && /tmp/tv/bin/pip install torch==2.15.0
    /tmp/tv/bin/python tools/peer_perceiver.py --threads 1
    /tmp/tv/bin/python tools/peer_perceiver.py --threads 2
It prints the median and the best step time over `--steps` steps after a warm-up.

On a GPU (docs/gpu.md), beside `NBAGENT_DEVICE=cuda cargo bench --features cuda --bench policy
-- device_step`: `--device cuda --preset paper --batch 2` is the paper's model (100^3 grid in
patches of 5, 2048 x 512 latents, 1 cross-attention head, 6 self-attention blocks of 8 heads of
64, tokens of 128) without the voxel skip; `--bf16` runs the step under torch's bf16 autocast.
"""

import argparse
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

CH, FF = 10, 4
LANG_LEN, LANG_DIM, ROT_BINS = 77, 384, 72
# configs/model/{cpu,paper}.toml: grid, patch, token_dim, latents, latent_dim, cross_heads, self_heads, dim_head, depth
PRESETS = {
    "cpu": (32, 4, 64, 128, 128, 4, 4, 32, 4),
    "paper": (100, 5, 128, 2048, 512, 1, 8, 64, 6),
}
GRID, PATCH, TD, LAT, LAT_DIM, CROSS_HEADS, SELF_HEADS, DH, DEPTH = PRESETS["cpu"]


class GEGLU(nn.Module):
    def forward(self, x):
        a, g = x.chunk(2, dim=-1)
        return a * F.gelu(g)


class FeedForward(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim * FF * 2), GEGLU(), nn.Linear(dim * FF, dim))

    def forward(self, x):
        return self.net(x)


class Attention(nn.Module):
    def __init__(self, q_dim, c_dim, out_dim, heads):
        super().__init__()
        self.heads = heads
        inner = heads * DH
        self.to_q = nn.Linear(q_dim, inner, bias=False)
        self.to_kv = nn.Linear(c_dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, out_dim)

    def forward(self, x, ctx):
        b, n, _ = x.shape
        m = ctx.shape[1]
        h = self.heads
        q = self.to_q(x).view(b, n, h, DH).transpose(1, 2)
        k, v = self.to_kv(ctx).chunk(2, dim=-1)
        k = k.reshape(b, m, h, DH).transpose(1, 2)
        v = v.reshape(b, m, h, DH).transpose(1, 2)
        att = (q @ k.transpose(-1, -2)) * DH ** -0.5
        out = att.softmax(dim=-1) @ v
        return self.to_out(out.transpose(1, 2).reshape(b, n, h * DH))


class Block(nn.Module):
    def __init__(self, dim, heads, ctx_dim=None):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(ctx_dim) if ctx_dim else None
        self.attn = Attention(dim, ctx_dim or dim, dim, heads)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = FeedForward(dim)

    def forward(self, x, ctx=None):
        q = self.norm_q(x)
        c = self.norm_ctx(ctx) if ctx is not None else q
        x = x + self.attn(q, c)
        return x + self.ff(self.norm_ff(x))


class PerceiverIO(nn.Module):
    def __init__(self):
        super().__init__()
        t = (GRID // PATCH) ** 3
        self.patch = nn.Linear(PATCH ** 3 * CH, TD // 2)
        self.proprio = nn.Linear(4, TD // 2)
        self.lang = nn.Linear(LANG_DIM, TD)
        self.pos = nn.Parameter(torch.randn(1, LANG_LEN + t, TD) * 0.02)
        self.register_buffer("pos_fixed", torch.randn(1, LANG_LEN + t, TD) * 0.1)
        self.latents = nn.Parameter(torch.randn(LAT, LAT_DIM) * 0.02)
        self.cross = Block(LAT_DIM, CROSS_HEADS, TD)
        self.blocks = nn.ModuleList([Block(LAT_DIM, SELF_HEADS) for _ in range(DEPTH)])
        self.dec_norm_q = nn.LayerNorm(TD)
        self.dec_norm_ctx = nn.LayerNorm(LAT_DIM)
        self.decoder = Attention(TD, LAT_DIM, TD, CROSS_HEADS)
        self.trans = nn.Linear(TD + TD // 2, PATCH ** 3)
        pooled = TD + TD // 2 + LAT_DIM
        self.pooled_norm = nn.LayerNorm(pooled)
        self.pooled_hidden = nn.Linear(pooled, 64)
        self.pooled_out = nn.Linear(64, 3 * ROT_BINS + 4)

    def forward(self, vox, proprio, lang):
        b, q, p = vox.shape[0], GRID // PATCH, PATCH
        t = q ** 3
        patches = (
            vox.view(b, CH, q, p, q, p, q, p).permute(0, 2, 4, 6, 3, 5, 7, 1).reshape(b, t, p ** 3 * CH)
        )
        vt = F.leaky_relu(self.patch(patches), 0.02)
        pr = F.leaky_relu(self.proprio(proprio), 0.02).unsqueeze(1).expand(b, t, TD // 2)
        seq = torch.cat([self.lang(lang), torch.cat([vt, pr], -1)], 1) + self.pos + self.pos_fixed
        x = self.latents.unsqueeze(0).expand(b, -1, -1)
        x = self.cross(x, seq)
        for blk in self.blocks:
            x = blk(x)
        dec = self.decoder(self.dec_norm_q(seq[:, LANG_LEN:]), self.dec_norm_ctx(x))
        u = torch.cat([dec, vt], -1)
        logits = self.trans(u)
        trans = logits.view(b, q, q, q, p, p, p).permute(0, 1, 4, 2, 5, 3, 6).reshape(b, GRID ** 3)
        pooled = self.pooled_norm(torch.cat([u.max(1).values, x.max(1).values], -1))
        out = self.pooled_out(F.leaky_relu(self.pooled_hidden(pooled), 0.02))
        r = 3 * ROT_BINS
        return trans, out[:, :r].view(b, 3, ROT_BINS), out[:, r:r + 2], out[:, r + 2:]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast (GPU)")
    args = ap.parse_args()
    global GRID, PATCH, TD, LAT, LAT_DIM, CROSS_HEADS, SELF_HEADS, DH, DEPTH
    GRID, PATCH, TD, LAT, LAT_DIM, CROSS_HEADS, SELF_HEADS, DH, DEPTH = PRESETS[args.preset]
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dev = torch.device(args.device)
    model = PerceiverIO().to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4)
    b = args.batch
    vox = (torch.rand(b, CH, GRID, GRID, GRID) * 2 - 1).to(dev)
    proprio = torch.tensor([[1.0, 0.04, 0.04, 0.5]] * b, device=dev)
    lang = (torch.rand(b, LANG_LEN, LANG_DIM) * 2 - 1).to(dev)
    tv = torch.tensor([(i * 3 % GRID) * GRID * GRID + 5 * GRID + 7 for i in range(b)], device=dev)
    tr = torch.tensor([[0, 36, 71]] * b, device=dev)
    tg = torch.tensor([i % 2 for i in range(b)], device=dev)
    tc = torch.zeros(b, dtype=torch.long, device=dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def step():
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=args.bf16):
            trans, rot, grip, coll = model(vox, proprio, lang)
        trans, rot, grip, coll = trans.float(), rot.float(), grip.float(), coll.float()
        loss = (
            F.cross_entropy(trans, tv)
            + F.cross_entropy(rot.reshape(-1, ROT_BINS), tr.reshape(-1)) * 3
            + F.cross_entropy(grip, tg)
            + F.cross_entropy(coll, tc)
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()

    n = sum(p.numel() for p in model.parameters())
    print(f"{args.preset} preset, {n} parameters, batch {b}, {args.device}, {torch.get_num_threads()} threads")
    for _ in range(10):
        step()
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        step()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    med = times[len(times) // 2]
    print(f"median {med:.1f} ms ({1e3 / med:.1f} it/s), best {times[0]:.1f} ms")


if __name__ == "__main__":
    main()
