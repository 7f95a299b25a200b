//! The `adacrop demo` pipeline as a library: its [`plan`] (sizes per preset, the targets and
//! methods, the training and adaptation configs they resolve to), running the steps
//! ([`run_demo`]: synthesise the source and target fields, train, evaluate, adapt, evaluate
//! again), the [`report`] (`report.json` as serde types, `report.md`, the printed summary) and
//! the [`figure`]; plus the [`plots`] of training and adaptation runs that `adacrop
//! train-source`, `adacrop adapt` and the demo draw.
//!
//! Errors are typed ([`DemoError`], [`FolderError`]); progress goes to an
//! [`adacrop_data::Progress`] and each phase's start and end to a callback, so the caller
//! decides how to show them.
//!
//! ```no_run
//! use adacrop_demo::{Phase, Plan, Preset, prepare_folder, run_demo};
//! let plan = Plan::new(Preset::Quick, 1);
//! let folder = prepare_folder(std::path::Path::new("runs/demo"))?;
//! let report = run_demo(&plan, &folder, &adacrop_data::NoProgress, &mut |phase| {
//!     if let Phase::Started { step, steps, name } = phase {
//!         eprintln!("[{step}/{steps}] {name}");
//!     }
//! })?;
//! println!("{}", adacrop_demo::report::summary_table(&report));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod error;
pub mod figure;
mod folder;
mod pipeline;
pub mod plan;
pub mod plots;
pub mod report;

pub use error::{DemoError, FolderError};
pub use folder::{DemoFolder, MARKER, OUTPUTS, prepare_folder};
pub use pipeline::{Phase, check_plan, run_demo, write_report};
pub use plan::{Plan, Preset, Sizes, TargetPlan};
pub use report::{DEMO_REPORT_FORMAT, DemoReport};
