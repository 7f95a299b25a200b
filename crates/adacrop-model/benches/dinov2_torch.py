#!/usr/bin/env python3
"""PyTorch side of the DINOv2 benchmark (run by `benches/dinov2.rs`, or by hand).

Builds a random ViT-S/14 (`facebook/dinov2-small` architecture: width 384, 12 blocks, 6 heads,
518x518 trained grid) with HF transformers, times its forward at 224x308 on the CPU and, with
`--out DIR`, writes `model.safetensors` + `config.json` (HF names) and `io.safetensors`
(`pixel_values`, reference `patch_tokens` [N, 384, 16, 22]) so the Rust side can load the same
weights and compare outputs at full size.

Prints `torch_ms_per_image <float>` (median of --reps batches after a warm-up).
Needs `pip install torch transformers safetensors`.
"""

import argparse
import json
import os
import time

import torch
from safetensors.torch import save_file
from transformers import Dinov2Config, Dinov2Model


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", help="folder for model.safetensors, config.json, io.safetensors")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--height", type=int, default=224)
    ap.add_argument("--width", type=int, default=308)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = Dinov2Config(
        hidden_size=384,
        num_hidden_layers=12,
        num_attention_heads=6,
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
    pixels = torch.randn(args.batch, 3, args.height, args.width)
    with torch.no_grad():
        out = model(pixel_values=pixels).last_hidden_state
        times = []
        for _ in range(args.reps):
            start = time.perf_counter()
            model(pixel_values=pixels)
            times.append((time.perf_counter() - start) * 1e3 / args.batch)
    times.sort()
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        model.save_pretrained(args.out, safe_serialization=True)
        gh, gw = args.height // 14, args.width // 14
        tokens = out[:, 1:, :].reshape(args.batch, gh, gw, -1).permute(0, 3, 1, 2).contiguous()
        save_file({"pixel_values": pixels, "patch_tokens": tokens}, os.path.join(args.out, "io.safetensors"))
        with open(os.path.join(args.out, "config.json")) as f:
            assert json.load(f)["hidden_size"] == 384
    print(f"torch {torch.__version__}, {args.threads} threads, attention {model.config._attn_implementation}")
    print(f"torch_ms_per_image {times[len(times) // 2]:.3f}")


if __name__ == "__main__":
    main()
