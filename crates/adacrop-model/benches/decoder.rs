//! Decoder benchmark (`cargo xtask bench decoder`): forward ms/image and training-step ms/image
//! (forward + MSE + backward + AdamW) of the paper's decoder at batch 16 and 64 for token grids
//! 16x16, 16x22 and 8x11, with the step split into forward / backward / optimiser; the step
//! through burn's `Conv2d` against the decoder's `conv3x3` (alternating steps); a per-layer
//! profile; and the same measurements of PyTorch (`benches/decoder_torch.py`) in the same run.
//!
//! Environment: `ADACROP_BENCH_REPS` (timed repetitions, default 3), `ADACROP_BENCH_TORCH=0`
//! skips PyTorch, `ADACROP_BENCH_QUICK=1` runs batch 16 on 16x16 only (add
//! `ADACROP_BENCH_PROFILE=1` for the per-layer profile); `ADACROP_BENCH_GRID=HxW` and
//! `ADACROP_BENCH_BATCH=N` restrict the rows (ours and PyTorch's) to one token grid and batch
//! size (the per-layer profile takes that grid's layer sizes); `ADACROP_BENCH_AB=0` skips the
//! A/B against burn's modules (for profiling).

/// The CLI's allocator (see `adacrop-cli`'s `main.rs`), so that the timings are the CLI's.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::collections::BTreeMap;
use std::process::Command;
use std::time::Instant;

use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_model::conv::{conv3x3, up_conv3x3};
use adacrop_model::decoder::{KeypointDecoder, KeypointDecoderConfig, TrainableParts};
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor};

fn reps() -> usize {
    std::env::var("ADACROP_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&r| r > 0)
        .unwrap_or(3)
}

/// Block until every queued operation on `t` has run (reading one value forces it).
fn sync<const D: usize>(t: &Tensor<D>) {
    let _ = t.clone().sum().into_scalar::<f32>();
}

/// Best-of-`reps` seconds of `f` after one warm-up call.
fn time(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

#[derive(Clone, Copy)]
struct StepTimes {
    forward: f64,
    backward: f64,
    optim: f64,
    total: f64,
}

fn inputs(device: &Device, n: usize, grid: (usize, usize)) -> (Tensor<4>, Tensor<4>) {
    let x = Tensor::<4>::random(
        [n, 384, grid.0, grid.1],
        Distribution::Normal(0.0, 1.0),
        device,
    );
    let y = Tensor::<4>::random(
        [n, 3, 4 * grid.0, 4 * grid.1],
        Distribution::Uniform(0.0, 1.0),
        device,
    );
    (x, y)
}

/// Multiply-add FLOPs (2 per MAC) of one image's training step for token grid `grid`: the
/// four 3x3 convolutions' forward, their weight gradients (as many FLOPs again) and the input
/// gradients of all but block 1's first convolution (its input, the frozen features, needs
/// none). Batch norm, ReLU, up-sampling and the 1x1 head are under 1 % and left out.
fn step_gflop(grid: (usize, usize)) -> f64 {
    let (h, w) = grid;
    let conv = |cin: usize, cout: usize, s: usize| 2.0 * (s * s * h * w * cin * cout * 9) as f64;
    let first = conv(384, 128, 2);
    let forward = first + conv(128, 128, 2) + conv(128, 64, 4) + conv(64, 64, 4);
    (3.0 * forward - first) / 1e9
}

fn bench_forward(n: usize, grid: (usize, usize), reps: usize) -> f64 {
    let device = default_device();
    let decoder = KeypointDecoderConfig::new().init(&device).valid();
    let (x, _) = inputs(&device, n, grid);
    time(reps, || sync(&decoder.forward(x.clone())))
}

type Forward = fn(&KeypointDecoder, Tensor<4>) -> Tensor<4>;

/// A decoder, its optimiser and one random batch, stepped one training step at a time.
struct Stepper {
    decoder: Option<KeypointDecoder>,
    optim: burn::optim::ModuleOptimizer,
    x: Tensor<4>,
    y: Tensor<4>,
    forward: Forward,
}

impl Stepper {
    fn new(n: usize, grid: (usize, usize), forward: Forward) -> Self {
        let device = default_autodiff_device();
        let (x, y) = inputs(&device, n, grid);
        Self {
            decoder: Some(
                KeypointDecoderConfig::new()
                    .init(&device)
                    .with_trainable(TrainableParts::ALL),
            ),
            optim: AdamWConfig::new().init(),
            x,
            y,
            forward,
        }
    }

    fn step(&mut self) -> StepTimes {
        let Some(decoder) = self.decoder.take() else {
            unreachable!("the decoder is put back after every step")
        };
        let t0 = Instant::now();
        let loss = ((self.forward)(&decoder, self.x.clone()) - self.y.clone())
            .powi_scalar(2)
            .mean();
        sync(&loss);
        let t1 = Instant::now();
        let grads = GradientsParams::from_grads(loss.backward(), &decoder);
        let t2 = Instant::now();
        let decoder = self.optim.step(1e-3, decoder, grads);
        sync(&decoder.head.weight.val());
        let t3 = Instant::now();
        self.decoder = Some(decoder);
        StepTimes {
            forward: (t1 - t0).as_secs_f64(),
            backward: (t2 - t1).as_secs_f64(),
            optim: (t3 - t2).as_secs_f64(),
            total: (t3 - t0).as_secs_f64(),
        }
    }
}

fn fastest(a: StepTimes, b: StepTimes) -> StepTimes {
    if b.total < a.total { b } else { a }
}

const SLOWEST: StepTimes = StepTimes {
    forward: f64::INFINITY,
    backward: f64::INFINITY,
    optim: f64::INFINITY,
    total: f64::INFINITY,
};

/// Best of `reps` training steps after one warm-up step.
fn bench_step(n: usize, grid: (usize, usize), reps: usize) -> StepTimes {
    let mut stepper = Stepper::new(n, grid, |d, x| d.forward(x));
    stepper.step();
    (0..reps).fold(SLOWEST, |best, _| fastest(best, stepper.step()))
}

/// The decoder's step against the same step with burn's `Conv2d` (its generic convolution
/// backward), alternating one step of each so that a load change on a shared machine hits
/// both alike; best of `reps` each, seconds.
fn bench_step_ab(n: usize, grid: (usize, usize), reps: usize) -> (f64, f64) {
    let mut burn_conv = Stepper::new(n, grid, |d, x| d.forward_with_burn_convs(x));
    let mut ours = Stepper::new(n, grid, |d, x| d.forward(x));
    burn_conv.step();
    ours.step();
    (0..reps).fold((f64::INFINITY, f64::INFINITY), |(a, b), _| {
        (a.min(burn_conv.step().total), b.min(ours.step().total))
    })
}

/// Forward and forward+backward time of each layer kind in isolation, at batch 16 and the sizes
/// of the decoder on a `gh x gw` token grid (block 1 at twice it, block 2 at four times).
fn profile_layers(reps: usize, (gh, gw): (usize, usize)) {
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::{BatchNormConfig, PaddingConfig2d};
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
    let device = default_autodiff_device();
    let n = 16;
    let up = |x: Tensor<4>| {
        let [_, _, h, w] = x.dims();
        interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(false)
                .with_output_size([2 * h, 2 * w]),
        )
    };
    println!(
        "\nper-layer profile, batch {n}, grid {gh}x{gw} (ms/image: forward | forward+backward)"
    );
    let rand = |shape: [usize; 4]| {
        Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device).require_grad()
    };
    let report = |name: &str, fwd: f64, both: f64| {
        println!(
            "  {name:<34} {:>7.2} | {:>7.2}",
            1e3 * fwd / n as f64,
            1e3 * both / n as f64
        );
    };
    {
        let x = rand([n, 384, gh, gw]);
        let fwd = time(reps, || sync(&up(x.clone())));
        let both = time(reps, || {
            let _ = up(x.clone()).sum().backward();
        });
        report(&format!("bilinear x2 384ch {gh}x{gw}"), fwd, both);
    }
    // Each convolution through burn's `Conv2d` module (burn's generic backward) and through
    // `adacrop_model::conv::conv3x3` (the decoder's op, handwritten backward); "w-grad only"
    // leaves the input untracked, as for block 1's first convolution (frozen features).
    let (b1, b2) = ((2 * gh, 2 * gw), (4 * gh, 4 * gw));
    for (cin, cout, (hh, ww)) in [(384, 128, b1), (128, 128, b1), (128, 64, b2), (64, 64, b2)] {
        let conv = Conv2dConfig::new([cin, cout], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(&device);
        let w = conv.weight.val();
        let x = Tensor::<4>::random([n, cin, hh, ww], Distribution::Normal(0.0, 1.0), &device);
        let xt = x.clone().require_grad();
        let fwd = time(reps, || sync(&conv.forward(x.clone())));
        let both = time(reps, || {
            let _ = conv.forward(xt.clone()).sum().backward();
        });
        report(
            &format!("burn conv3x3 {cin}->{cout} at {hh}x{ww}"),
            fwd,
            both,
        );
        let both = time(reps, || {
            let _ = conv.forward(x.clone()).sum().backward();
        });
        report("  w-grad only", f64::NAN, both);
        let fwd = time(reps, || sync(&conv3x3(x.clone(), w.clone())));
        let both = time(reps, || {
            let _ = conv3x3(xt.clone(), w.clone()).sum().backward();
        });
        report(
            &format!("ours conv3x3 {cin}->{cout} at {hh}x{ww}"),
            fwd,
            both,
        );
        let both = time(reps, || {
            let _ = conv3x3(x.clone(), w.clone()).sum().backward();
        });
        report("  w-grad only", f64::NAN, both);
    }
    // The decoder's up-sampled convolutions (`up_conv3x3`: computed at the input's
    // resolution), the first of each block; block 1's with the weight gradient only, as trained.
    for (cin, cout, (hh, ww), weight_only) in [(384, 128, (gh, gw), true), (128, 64, b1, false)] {
        let w = Tensor::<4>::random([cout, cin, 3, 3], Distribution::Normal(0.0, 0.05), &device)
            .require_grad();
        let x = Tensor::<4>::random([n, cin, hh, ww], Distribution::Normal(0.0, 1.0), &device);
        let xt = if weight_only {
            x.clone()
        } else {
            x.clone().require_grad()
        };
        let fwd = time(reps, || sync(&up_conv3x3(x.clone(), w.clone())));
        let both = time(reps, || {
            let _ = up_conv3x3(xt.clone(), w.clone()).sum().backward();
        });
        report(
            &format!(
                "ours up x2 + conv3x3 {cin}->{cout} from {hh}x{ww}{}",
                if weight_only { ", w-grad" } else { "" }
            ),
            fwd,
            both,
        );
    }
    // The GEMM a 3x3 convolution 384->128 at block 1's size reduces to (one of its nine kernel taps
    // over the zero-padded batch): what flex's matrix multiply reaches on that shape bounds
    // what any convolution written on it could.
    {
        let plain = default_device();
        let (m, k, c) = (n * (b1.0 + 2) * (b1.1 + 2), 384, 128);
        let a = Tensor::<2>::random([m, k], Distribution::Normal(0.0, 1.0), &plain);
        let b = Tensor::<2>::random([k, c], Distribution::Normal(0.0, 1.0), &plain);
        let s = time(reps, || sync(&a.clone().matmul(b.clone())));
        println!(
            "  {:<34} {:>7.0} GFLOP/s",
            format!("matmul {m}x{k}x{c}"),
            2.0 * (m * k * c) as f64 / s / 1e9
        );
    }
    for (c, (h, w)) in [(128, b1), (64, b2)] {
        let bn = BatchNormConfig::new(c).init(&device);
        let x = rand([n, c, h, w]);
        let fwd = time(reps, || sync(&bn.forward(x.clone())));
        let both = time(reps, || {
            let _ = bn.forward(x.clone()).sum().backward();
        });
        report(&format!("batch norm (train) {c}ch {h}x{w}"), fwd, both);
        let fwd = time(reps, || sync(&burn::tensor::activation::relu(x.clone())));
        let both = time(reps, || {
            let _ = burn::tensor::activation::relu(x.clone()).sum().backward();
        });
        report(&format!("relu {c}ch {h}x{w}"), fwd, both);
    }
}

/// Run the PyTorch twin on the same grids and batches (`quick`: its ViT at 224x224 only) and parse
/// its `key value` lines (ms/image).
fn torch_results(
    quick: bool,
    grids: &[(usize, usize)],
    batches: &[usize],
) -> Option<BTreeMap<String, f64>> {
    if std::env::var("ADACROP_BENCH_TORCH").is_ok_and(|v| v == "0") {
        return None;
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/decoder_torch.py");
    let mut cmd = Command::new("python3");
    cmd.arg(script)
        .arg("--threads")
        .arg("2")
        .arg("--reps")
        .arg(reps().to_string())
        .arg("--grids")
        .arg(
            grids
                .iter()
                .map(|(h, w)| format!("{h}x{w}"))
                .collect::<Vec<_>>()
                .join(","),
        )
        .arg("--batches")
        .arg(
            batches
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(","),
        );
    if quick {
        cmd.arg("--quick");
    }
    let out = match cmd.output() {
        Ok(out) if out.status.success() => out,
        Ok(out) => {
            eprintln!(
                "PyTorch benchmark failed (is torch installed? `pip install torch`): {}",
                String::from_utf8_lossy(&out.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            );
            return None;
        }
        Err(e) => {
            eprintln!("cannot run python3: {e}");
            return None;
        }
    };
    let text = String::from_utf8_lossy(&out.stdout);
    let mut map = BTreeMap::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("RESULT ") {
            let mut parts = rest.split_whitespace();
            if let (Some(k), Some(v)) = (parts.next(), parts.next().and_then(|v| v.parse().ok())) {
                map.insert(k.to_string(), v);
            }
        } else {
            println!("  [torch] {line}");
        }
    }
    Some(map)
}

fn main() {
    let reps = reps();
    let quick = std::env::var("ADACROP_BENCH_QUICK").is_ok_and(|v| v == "1");
    let threads = rayon::current_num_threads();
    println!(
        "decoder benchmark: burn 0.22.1 flex, {threads} threads, best of {reps} after 1 warm-up, ms/image"
    );
    let grids: Vec<(usize, usize)> = match std::env::var("ADACROP_BENCH_GRID").ok() {
        Some(g) => match g.split_once('x').map(|(a, b)| (a.parse(), b.parse())) {
            Some((Ok(a), Ok(b))) => vec![(a, b)],
            _ => {
                eprintln!("ADACROP_BENCH_GRID must be HxW (token grid), got {g:?}");
                std::process::exit(2);
            }
        },
        None if quick => vec![(16, 16)],
        None => vec![(16, 16), (16, 22), (8, 11)],
    };
    let batches: Vec<usize> = match std::env::var("ADACROP_BENCH_BATCH").ok() {
        Some(b) => match b.parse() {
            Ok(b) if b > 0 => vec![b],
            _ => {
                eprintln!("ADACROP_BENCH_BATCH must be a positive integer, got {b:?}");
                std::process::exit(2);
            }
        },
        None if quick => vec![16],
        None => vec![16, 64],
    };
    let (grids, batches) = (grids.as_slice(), batches.as_slice());
    let mut ours = BTreeMap::new();
    println!(
        "  {:<16} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "config", "forward", "step", "step.fwd", "step.bwd", "step.opt"
    );
    for &grid in grids {
        for &n in batches {
            let fwd = bench_forward(n, grid, reps);
            let step = bench_step(n, grid, reps);
            let per = |s: f64| 1e3 * s / n as f64;
            let key = format!("{}x{}_b{n}", grid.0, grid.1);
            println!(
                "  {key:<16} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
                per(fwd),
                per(step.total),
                per(step.forward),
                per(step.backward),
                per(step.optim)
            );
            ours.insert(format!("decoder_forward_{key}"), per(fwd));
            ours.insert(format!("decoder_step_{key}"), per(step.total));
        }
    }
    let ab = !std::env::var("ADACROP_BENCH_AB").is_ok_and(|v| v == "0");
    if ab {
        println!(
            "\n  step with burn's Conv2d (generic backward) vs the decoder's conv3x3, alternating, \
             best of {}, ms/image",
            reps.max(5)
        );
    }
    for &grid in grids.iter().filter(|_| ab) {
        for &n in batches {
            let key = format!("{}x{}_b{n}", grid.0, grid.1);
            let (burn_conv, ours) = bench_step_ab(n, grid, reps.max(5));
            println!(
                "  {key:<16} burn conv {:>8.2}, ours {:>8.2}, speed-up {:.2}x",
                1e3 * burn_conv / n as f64,
                1e3 * ours / n as f64,
                burn_conv / ours
            );
        }
    }
    if !quick || std::env::var("ADACROP_BENCH_PROFILE").is_ok_and(|v| v == "1") {
        // The first grid asked for (16x16 by default).
        profile_layers(reps, grids[0]);
    }
    println!("\nPyTorch (benches/decoder_torch.py), same machine, same run:");
    let Some(torch) = torch_results(quick, grids, batches) else {
        println!("  skipped");
        return;
    };
    println!(
        "\n  {:<34} {:>9} {:>9} {:>12}",
        "measurement", "burn", "torch", "burn/torch"
    );
    for (key, burn_ms) in &ours {
        if let Some(torch_ms) = torch.get(key) {
            println!(
                "  {key:<34} {burn_ms:>9.2} {torch_ms:>9.2} {:>12.2}",
                burn_ms / torch_ms
            );
        }
    }
    println!("\n  effective GFLOP/s of the training step (3x3 convolutions' FLOPs / step time)");
    for &grid in grids {
        for &n in batches {
            let key = format!("{}x{}_b{n}", grid.0, grid.1);
            let step = format!("decoder_step_{key}");
            if let (Some(b), Some(t)) = (ours.get(&step), torch.get(&step)) {
                let g = step_gflop(grid);
                println!(
                    "  {key:<16} {g:>5.2} GFLOP/image: burn {:>6.0}, torch {:>6.0}",
                    g / (b / 1e3),
                    g / (t / 1e3)
                );
            }
        }
    }
    for (key, torch_ms) in &torch {
        if key.starts_with("vit") {
            println!("  {key:<34} {:>9} {torch_ms:>9.2}", "-");
        }
    }
}
