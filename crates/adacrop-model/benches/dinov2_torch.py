#!/usr/bin/env python3
"""PyTorch side of the DINOv2 benchmark (run by `benches/dinov2.rs`, or by hand).

With `--out DIR` and no model there yet, builds a random DINOv2 (`--size small`: the
`facebook/dinov2-small` architecture, width 384, 12 blocks, 6 heads, 518x518 trained grid;
`--size base`: width 768, 12 heads) with HF transformers and writes `model.safetensors` +
`config.json` (HF names) and `io.safetensors` (`pixel_values` [--io-batch, 3, H, W] and the
reference `patch_tokens` [N, D, H/14, W/14]) so the Rust side can load the same weights and
compare outputs at full size. With a model already in DIR it loads it instead (the benchmark
calls the script once per round, alternating with the Rust side).

For every batch of `--batches` it prints `torch_ms_per_image <batch> <float>`: the median over
`--reps` forward passes (after one warm-up) of the time per image, `torch.no_grad()`, SDPA
attention, `--threads` intra-op threads.
Needs `pip install torch transformers safetensors`.
"""

import argparse
import json
import os
import time

import torch
from safetensors.torch import save_file
from transformers import Dinov2Config, Dinov2Model

WIDTHS = {"small": (384, 6), "base": (768, 12)}


def build_random(size: str) -> Dinov2Model:
    torch.manual_seed(0)
    width, heads = WIDTHS[size]
    config = Dinov2Config(
        hidden_size=width,
        num_hidden_layers=12,
        num_attention_heads=heads,
        image_size=518,
        patch_size=14,
    )
    model = Dinov2Model(config).eval()
    with torch.no_grad():  # random but not degenerate: position embeddings and layer scales matter
        for name, p in model.named_parameters():
            if name.endswith("lambda1"):
                p.copy_(0.5 + 0.1 * torch.randn_like(p))
            elif "position_embeddings" in name or "cls_token" in name:
                p.copy_(0.5 * torch.randn_like(p))
    return model


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True, help="folder of model.safetensors, config.json, io.safetensors")
    ap.add_argument("--size", choices=sorted(WIDTHS), default="small")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", default="1,16", help="comma-separated batch sizes to time")
    ap.add_argument("--io-batch", type=int, default=2, help="batch of the saved reference input")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--height", type=int, default=224)
    ap.add_argument("--width", type=int, default=308)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    weights = os.path.join(args.out, "model.safetensors")
    if os.path.exists(weights):
        model = Dinov2Model.from_pretrained(args.out, attn_implementation="sdpa").eval()
    else:
        model = build_random(args.size)
        os.makedirs(args.out, exist_ok=True)
        model.save_pretrained(args.out, safe_serialization=True)
        with open(os.path.join(args.out, "config.json")) as f:
            assert json.load(f)["hidden_size"] == WIDTHS[args.size][0]
        torch.manual_seed(1)
        pixels = torch.randn(args.io_batch, 3, args.height, args.width)
        with torch.no_grad():
            out = model(pixel_values=pixels).last_hidden_state
        gh, gw = args.height // 14, args.width // 14
        tokens = out[:, 1:, :].reshape(args.io_batch, gh, gw, -1).permute(0, 3, 1, 2).contiguous()
        save_file({"pixel_values": pixels, "patch_tokens": tokens}, os.path.join(args.out, "io.safetensors"))
    print(f"torch {torch.__version__}, {args.threads} threads, attention {model.config._attn_implementation}")
    for batch in [int(b) for b in args.batches.split(",")]:
        pixels = torch.randn(batch, 3, args.height, args.width)
        times = []
        with torch.no_grad():
            model(pixel_values=pixels)
            for _ in range(args.reps):
                start = time.perf_counter()
                model(pixel_values=pixels)
                times.append((time.perf_counter() - start) * 1e3 / batch)
        times.sort()
        print(f"torch_ms_per_image {batch} {times[len(times) // 2]:.3f}")


if __name__ == "__main__":
    main()
