//! `adacrop prior`: print the geometric prior of a rig as a table or as JSON.

use std::path::PathBuf;

use adacrop_geometry::{CameraPrior, GeometricPrior, Rig};
use anyhow::Context;

/// Arguments of `adacrop prior`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Rig JSON file (camera, mount, field); the built-in default rig when omitted.
    #[arg(long, value_name = "FILE")]
    pub rig: Option<PathBuf>,
    /// Print the prior as one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Load the rig, compute its prior and print it.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (rig, source) = match &args.rig {
        Some(path) => (Rig::from_json_file(path)?, path.display().to_string()),
        None => (Rig::default_rig(), "built-in default rig".to_string()),
    };
    let prior = GeometricPrior::from_rig(&rig)
        .with_context(|| format!("{source}: cannot compute the geometric prior"))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&prior)?);
    } else {
        print!("{}", table(&rig, &prior, &source));
    }
    Ok(())
}

/// The readable table of the prior.
fn table(rig: &Rig, prior: &GeometricPrior, source: &str) -> String {
    let c = &rig.camera;
    let mut out = String::new();
    let mut line = |s: String| {
        out.push_str(s.trim_end());
        out.push('\n');
    };
    line(format!("geometric prior of {source}"));
    let baseline = c
        .baseline_m
        .map_or("monocular".to_string(), |b| format!("baseline {b} m"));
    line(format!(
        "  camera {}x{}, fx {} fy {}, cx {} cy {}, {baseline}",
        c.width, c.height, c.fx, c.fy, c.cx, c.cy
    ));
    line(format!(
        "  mount height {} m, tilt down {} deg; rows {} m apart, robot {} m wide",
        rig.mount.height_m,
        rig.mount.tilt_down_deg,
        rig.field.row_spacing_m,
        rig.field.robot_width_m
    ));
    line(String::new());
    line(format!(
        "  {:<36} [{:+.3}, {:+.3}]",
        "lateral offset range (m)",
        prior.lateral_offset_range_m[0],
        prior.lateral_offset_range_m[1]
    ));
    line(format!(
        "  {:<36} {:.1}",
        "intercept row v (px)", prior.intercept_row_v
    ));
    line(format!(
        "  {:<36} {:.2}",
        "canonical base width (px)", prior.base_width_px
    ));
    line(format!(
        "  {:<36} {}",
        "canonical intercept disparity (px)",
        prior
            .intercept_disparity_px
            .map_or("- (monocular)".to_string(), |d| format!("{d:.2}"))
    ));
    line(String::new());
    line(format!(
        "  {:<7} {:<20} {:<22} {:<22}",
        "camera", "vanishing point", "left intercept u", "right intercept u"
    ));
    let mut row = |name: &str, p: &CameraPrior| {
        line(format!(
            "  {:<7} {:<20} {:<22} {:<22}",
            name,
            format!("({:.2}, {:.2})", p.vanishing_point[0], p.vanishing_point[1]),
            format!(
                "[{:.2}, {:.2}]",
                p.left_intercept_u[0], p.left_intercept_u[1]
            ),
            format!(
                "[{:.2}, {:.2}]",
                p.right_intercept_u[0], p.right_intercept_u[1]
            ),
        ));
    };
    row("left", &prior.left);
    if let Some(r) = &prior.right {
        row("right", r);
    }
    out
}
