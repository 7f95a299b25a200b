//! One module per subcommand: each has an `Args` (clap) and a `run(Args)`.

pub mod adapt;
pub mod cache;
pub mod demo;
pub mod eval;
pub mod inspect;
pub mod predict;
pub mod prior;
pub mod show;
pub mod synth;
pub mod train_source;
