//! End to end through the real `adacrop` binary on tiny sizes: synth (source and target) ->
//! train-source -> eval -> adapt (geometric, oracle) -> eval, checking the files, the report
//! fields and their values, that the source checkpoint is never modified, and the overlays;
//! plus the demo's output-folder rules.

mod common;

use common::*;

/// Adapt `run` to `target` with `method`; returns the adapted run folder.
fn adapt(
    root: &std::path::Path,
    run: &std::path::Path,
    target: &std::path::Path,
    config: &std::path::Path,
    method: &str,
) -> Res<std::path::PathBuf> {
    let out = root.join("runs").join(format!("adapt-{method}"));
    ok(&[
        "adapt",
        "--checkpoint",
        s(run),
        "--target",
        s(target),
        "--config",
        s(config),
        "--out",
        s(&out),
        "--eval",
        s(target),
        "--method",
        method,
    ])?;
    Ok(out)
}

/// Equal up to float noise of a different batching (relative 1e-4).
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1.0)
}

#[test]
fn synth_train_eval_adapt_eval() -> R {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path();
    let source = root.join("data").join("early-corn");
    let target = root.join("data").join("late-brown-corn");
    synth("early-corn", 10, "val=2", 11, &source)?;
    synth("late-brown-corn", 10, "adapt=6,val=4", 12, &target)?;
    let train_config = root.join("train.json");
    tiny_train_config(&train_config, 3)?;
    let run = root.join("runs").join("source");
    ok(&[
        "train-source",
        "--data",
        s(&source),
        "--config",
        s(&train_config),
        "--out",
        s(&run),
    ])?;
    let ckpt = run.join("checkpoint");
    let source_bytes = snapshot(&ckpt)?;
    assert!(
        source_bytes
            .keys()
            .any(|p| p.extension().is_some_and(|e| e == "safetensors")),
        "the source checkpoint holds the decoder weights: {:?}",
        source_bytes.keys().collect::<Vec<_>>()
    );

    // Before: the source model on the target's labelled val split, with overlays.
    let overlays = root.join("overlays");
    let before_json = ok(&[
        "eval",
        "--checkpoint",
        s(&run),
        "--data",
        s(&target),
        "--json",
        "--overlays",
        s(&overlays),
    ])?;
    let before = eval_l1(&before_json)?;
    let v: serde_json::Value = serde_json::from_str(&before_json)?;
    assert_eq!(
        v["images"], 4,
        "the 4 val frames are evaluated (not the adapt frames)"
    );
    for l1 in before {
        assert!((0.0..2000.0).contains(&l1), "before L1 {l1}");
    }
    let mut pngs: Vec<_> = std::fs::read_dir(&overlays)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    pngs.sort();
    assert_eq!(pngs.len(), 4, "one overlay per val image");
    for p in &pngs {
        let (w, h) = image::image_dimensions(p)?;
        // Labels and prediction side by side, each the 320x224 frame padded by the same border.
        assert!(h > 224 && (h - 224) % 2 == 0, "{}: height {h}", p.display());
        let pad = (h - 224) / 2;
        assert_eq!(w, 2 * (320 + 2 * pad) + 8, "{}: {w}x{h}", p.display());
    }

    // Adapt with the paper's method and with the oracle.
    let adapt_config = root.join("adapt.json");
    tiny_adapt_config(&adapt_config)?;
    let mut after_by_method = Vec::new();
    for method in ["geometric", "oracle"] {
        let out = adapt(root, &run, &target, &adapt_config, method)?;
        let report = read_json(&out.join("report.json"))?;
        assert_eq!(report["method"], method);
        assert_eq!(report["pairs"], 6, "the 6 adapt pairs are used");
        assert_eq!(report["stereo"], true);
        let config = read_json(&out.join("config.json"))?;
        assert_eq!(
            config["stage2"]["iterations"], 2,
            "the given config is resolved into the run"
        );
        assert_eq!(config["method"], method, "--method is recorded");
        let timings = report["timings"].as_object().ok_or("timings")?;
        for (phase, t) in timings {
            let t = t.as_f64().ok_or("timing")?;
            assert!(t.is_finite() && t >= 0.0, "timing {phase} = {t}");
        }
        let iterations = report["iterations"].as_array().ok_or("iterations")?;
        assert!(iterations.len() <= 2);
        for it in iterations {
            let images = it["counts"]["images"].as_u64().ok_or("images")?;
            assert!(
                (1..=12).contains(&images),
                "pseudo-labelled images {images} of 12"
            );
        }
        if method == "oracle" {
            assert_eq!(iterations.len(), 2, "the oracle always has labels");
            for it in iterations {
                assert_eq!(
                    it["counts"]["images"], 12,
                    "oracle labels every image of 6 pairs"
                );
            }
        } else {
            let gate = &report["gate"];
            assert_eq!(gate["pairs"], 6);
            let fraction = gate["fraction"].as_f64().ok_or("fraction")?;
            assert!((0.0..=1.0).contains(&fraction));
            assert_eq!(
                gate["adapt"].as_bool(),
                Some(fraction > gate["min_fraction"].as_f64().unwrap_or(0.5))
            );
        }
        // The adapt report's first evaluation is the source model: the same numbers as eval.
        let evals = report["eval"].as_array().ok_or("eval")?;
        let stage1_ran = report["stage1"]["status"] == "ran";
        // A run that composes keypoints of other steps evaluates the composition last.
        let transfer = evals.last().is_some_and(|e| e["after"] == "transfer");
        assert_eq!(
            evals.len(),
            2 + usize::from(stage1_ran) + iterations.len() + usize::from(transfer),
            "one evaluation before, after AdaBN, after stage 1 (if it ran), after each iteration and of a transfer: {evals:?}"
        );
        assert_eq!(evals[0]["after"], "before");
        assert_eq!(evals[1]["after"], "AdaBN");
        for k in 0..3 {
            let a = evals[0]["mean_l1_px"][k].as_f64().ok_or("l1")?;
            assert!(
                close(a, before[k]),
                "adapt's before {a} vs eval's {}",
                before[k]
            );
        }
        assert!(out.join("table.md").is_file());
        // The adapted checkpoint, evaluated with the ordinary eval.
        let after = eval_l1(&ok(&[
            "eval",
            "--checkpoint",
            s(&out),
            "--data",
            s(&target),
            "--json",
        ])?)?;
        // `checkpoint/` holds the kept step (`report.json` `kept.step`).
        let kept_step = report["kept"]["step"].as_str().ok_or("kept step")?;
        let kept = evals
            .iter()
            .find(|e| e["after"] == kept_step)
            .ok_or("an evaluation of the kept step")?;
        for k in 0..3 {
            let a = kept["mean_l1_px"][k].as_f64().ok_or("l1")?;
            // The saved checkpoint reproduces the in-memory model up to float rounding (1e-3).
            assert!(
                (a - after[k]).abs() <= 1e-3 * a.abs().max(1.0),
                "adapt's eval of the kept step ({kept_step}) {a} vs eval's {}",
                after[k]
            );
        }
        after_by_method.push((method, after));
        // The source checkpoint is never modified.
        assert_eq!(
            snapshot(&ckpt)?,
            source_bytes,
            "adapt ({method}) modified the source checkpoint"
        );
    }
    // A tiny run is noisy (4 val images of a 3-epoch source model at 56x84 input, whose
    // intercepts are off by hundreds of pixels), so only the vanishing point is bounded here:
    // adaptation must not make it worse by more than 25 % + 10 px. On such a weak model even the
    // oracle's 2 iterations can move an intercept by far more than that; the full-size
    // before/after numbers are the demo's (docs/reproduce.md).
    for (method, after) in &after_by_method {
        assert!(
            after[0] <= 1.25 * before[0] + 10.0,
            "{method}: VP L1 {:.1} px after vs {:.1} px before (per keypoint {after:?} vs {before:?})",
            after[0],
            before[0]
        );
    }
    Ok(())
}

#[test]
fn demo_refuses_a_foreign_folder_and_an_unwritable_one() -> R {
    let tmp = tempfile::tempdir()?;
    let foreign = tmp.path().join("mine");
    std::fs::create_dir_all(&foreign)?;
    std::fs::write(foreign.join("notes.txt"), "keep me")?;
    let err = fails_cleanly(&["demo", "--quick", "--out", s(&foreign)])?;
    assert!(
        err.contains("not a demo folder") && err.contains("mine"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(foreign.join("notes.txt"))?,
        "keep me"
    );
    assert_eq!(
        std::fs::read_dir(&foreign)?.count(),
        1,
        "nothing was written"
    );

    let file = tmp.path().join("file");
    std::fs::write(&file, "x")?;
    let err = fails_cleanly(&["demo", "--quick", "--out", s(&file.join("demo"))])?;
    assert!(err.contains("file/demo"), "{err}");
    let err = fails_cleanly(&["demo", "--quick", "--out", s(&file)])?;
    assert!(err.contains("not a folder"), "{err}");
    assert_eq!(std::fs::read_to_string(&file)?, "x");
    Ok(())
}
