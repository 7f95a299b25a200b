//! Writes one plot of each kind, and a captioned image, into a folder (first argument; default
//! `adacrop-plot-gallery` in the system's temporary folder), to look at:
//! `cargo run --release -p adacrop-plot --example gallery -- /tmp/gallery`.

use std::path::PathBuf;

use adacrop_plot::{
    Panel, ScatterPanel, ScatterSeries, Series, before_after_panels, draw_text, line_panels,
    text_width,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args_os().nth(1).map_or_else(
        || std::env::temp_dir().join("adacrop-plot-gallery"),
        PathBuf::from,
    );
    std::fs::create_dir_all(&out)?;

    let epochs: Vec<f64> = (1..=30).map(f64::from).collect();
    let loss = Series {
        name: "train loss (mean over the epoch)".into(),
        points: epochs
            .iter()
            .map(|&e| (e, 0.8 * (-e / 6.0).exp() + 0.004))
            .collect(),
    };
    let val = ["vanishing point", "left intercept", "right intercept"]
        .iter()
        .enumerate()
        .map(|(k, name)| Series {
            name: (*name).to_string(),
            points: epochs
                .iter()
                .map(|&e| {
                    (
                        e,
                        (40.0 + 10.0 * k as f64) * (-e / 8.0).exp() + 3.0 + k as f64,
                    )
                })
                .collect(),
        })
        .collect();
    line_panels(
        &out.join("loss.png"),
        &[
            Panel {
                title: "Source training: train loss per epoch".into(),
                x_label: "epoch".into(),
                y_label: "loss (log scale)".into(),
                series: vec![loss],
                log_y: true,
            },
            Panel {
                title: "Validation mean L1 per keypoint (40 images)".into(),
                x_label: "epoch".into(),
                y_label: "mean L1 (px)".into(),
                series: val,
                log_y: false,
            },
        ],
    )?;

    let fields = [
        ("late-green corn", [(18.0, 6.5), (25.0, 9.0), (22.0, 8.0)]),
        (
            "late-brown corn",
            [(42.0, 12.0), (55.0, 30.0), (60.0, 24.0)],
        ),
        ("orchard", [(9.0, 9.5), (31.0, 14.0), (28.0, 33.0)]),
    ];
    let panels: Vec<ScatterPanel> = ["vanishing point", "left intercept", "right intercept"]
        .iter()
        .enumerate()
        .map(|(k, keypoint)| ScatterPanel {
            caption: (*keypoint).to_string(),
            x_label: "mean L1 before adaptation (px)".into(),
            y_label: "after (px)".into(),
            series: fields
                .iter()
                .map(|(name, points)| ScatterSeries {
                    name: (*name).to_string(),
                    points: vec![points[k]],
                })
                .collect(),
        })
        .collect();
    before_after_panels(
        &out.join("before_after.png"),
        "Mean L1 per field, before and after adaptation",
        &panels,
    )?;

    let mut img = image::RgbImage::from_pixel(360, 60, image::Rgb([48, 48, 48]));
    let caption = "source model";
    let x = (360 - text_width(18.0, caption) as i32) / 2;
    draw_text(&mut img, x, 8, 18.0, caption, [235, 235, 235]);
    draw_text(&mut img, 8, 34, 14.0, "late-brown-corn", [255, 210, 90]);
    img.save(out.join("caption.png"))?;
    println!(
        "wrote loss.png, before_after.png and caption.png to {}",
        out.display()
    );
    Ok(())
}
