#!/usr/bin/env python3
"""PyTorch twin of benches/decoder.rs: the same keypoint decoder (bilinear x2 + 2x(conv3x3 no
bias + BN + ReLU), twice; conv1x1 head) forward and training step (forward + MSE + backward +
AdamW), and a ViT-S/14 forward (random weights), in ms/image.

Run by `cargo xtask bench decoder` (which passes --threads 2); standalone:
    python3 crates/adacrop-model/benches/decoder_torch.py --threads 2
Prints `RESULT <key> <ms/image>` lines that the Rust benchmark compares with its own numbers.
Needs only `pip install torch`.
"""

import argparse
import time

import torch
from torch import nn


def up_block(cin, cout):
    return nn.Sequential(
        nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def decoder(dim=384):
    return nn.Sequential(up_block(dim, 128), up_block(128, 64), nn.Conv2d(64, 3, 1))


class Block(nn.Module):
    """Pre-norm ViT block with LayerScale (DINOv2 layout)."""

    def __init__(self, dim, heads):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.ls1 = nn.Parameter(torch.full((dim,), 1e-5))
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.ls2 = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x):
        h = self.norm1(x)
        x = x + self.ls1 * self.attn(h, h, h, need_weights=False)[0]
        return x + self.ls2 * self.mlp(self.norm2(x))


class VitS14(nn.Module):
    """ViT-S/14 (D 384, 12 blocks, 6 heads) returning the patch-token grid [N, 384, H/14, W/14]."""

    def __init__(self, dim=384, depth=12, heads=6):
        super().__init__()
        self.patch = nn.Conv2d(3, dim, 14, stride=14)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.blocks = nn.ModuleList(Block(dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, x):
        n, _, h, w = x.shape
        t = self.patch(x).flatten(2).transpose(1, 2)
        pos = torch.zeros(1, t.shape[1] + 1, t.shape[2])  # stands in for interpolated pos-embeds
        t = torch.cat([self.cls.expand(n, -1, -1), t], 1) + pos
        for b in self.blocks:
            t = b(t)
        t = self.norm(t)[:, 1:]
        return t.transpose(1, 2).reshape(n, -1, h // 14, w // 14)


def best_of(reps, fn):
    fn()
    best = float("inf")
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def positive_ints(text, sep):
    values = [int(v) for v in text.split(sep)]
    if any(v <= 0 for v in values):
        raise ValueError(text)
    return values


def grid_list(text):
    """`HxW,HxW,...` -> [(H, W), ...]."""
    try:
        grids = [tuple(positive_ints(g, "x")) for g in text.split(",")]
        if any(len(g) != 2 for g in grids):
            raise ValueError(text)
        return grids
    except ValueError:
        raise argparse.ArgumentTypeError(f"token grids must be HxW,..., got {text!r}")


def batch_list(text):
    """`N,N,...` -> [N, ...]."""
    try:
        return positive_ints(text, ",")
    except ValueError:
        raise argparse.ArgumentTypeError(f"batch sizes must be N,..., got {text!r}")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="the ViT-S/14 forward at 224x224 only")
    parser.add_argument(
        "--grids", type=grid_list, default="16x16,16x22,8x11", help="token grids, HxW,..."
    )
    parser.add_argument("--batches", type=batch_list, default="16,64", help="batch sizes, N,...")
    parser.add_argument("--no-vit", action="store_true", help="the decoder only")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, best of {args.reps}")
    grids, batches = args.grids, args.batches
    for gh, gw in grids:
        for n in batches:
            key = f"{gh}x{gw}_b{n}"
            x = torch.randn(n, 384, gh, gw)
            y = torch.rand(n, 3, 4 * gh, 4 * gw)
            model = decoder()
            model.eval()
            with torch.no_grad():
                fwd = best_of(args.reps, lambda: model(x))
            model.train()
            opt = torch.optim.AdamW(model.parameters(), lr=1e-3)

            def step():
                opt.zero_grad(set_to_none=True)
                loss = ((model(x) - y) ** 2).mean()
                loss.backward()
                opt.step()

            st = best_of(args.reps, step)
            print(f"RESULT decoder_forward_{key} {1e3 * fwd / n:.3f}")
            print(f"RESULT decoder_step_{key} {1e3 * st / n:.3f}")
    if args.no_vit:
        return
    vit = VitS14().eval()
    for h, w in [(224, 224)] if args.quick else [(224, 224), (224, 308)]:
        n = 8
        img = torch.randn(n, 3, h, w)
        with torch.no_grad():
            t = best_of(max(1, args.reps - 1), lambda: vit(img))
        print(f"RESULT vit_s14_forward_{h}x{w}_b{n} {1e3 * t / n:.3f}")


if __name__ == "__main__":
    main()
