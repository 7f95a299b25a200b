//! One module per subcommand: each has an `Args` (clap) and a `run(Args)`; `args` holds the
//! arguments several subcommands share.

pub mod adapt;
pub mod args;
pub mod cache;
pub mod demo;
pub mod eval;
pub mod follow;
pub mod import;
pub mod inspect;
pub mod labels;
pub mod predict;
pub mod prior;
pub mod show;
pub mod synth;
pub mod train_source;
