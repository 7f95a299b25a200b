//! Helpers shared by the CLI integration tests: run the real `adacrop` binary and check how it
//! exited.
#![allow(dead_code)] // each test file uses a different subset

use std::path::Path;
use std::process::{Command, Output};

/// The result type of the tests.
pub type R = Result<(), Box<dyn std::error::Error>>;

/// Run `adacrop` with `args`.
pub fn adacrop(args: &[&str]) -> Result<Output, std::io::Error> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

/// Run `adacrop` and require success; returns stdout.
pub fn ok(args: &[&str]) -> Result<String, Box<dyn std::error::Error>> {
    let out = adacrop(args)?;
    if !out.status.success() {
        return Err(format!(
            "adacrop {args:?} failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        )
        .into());
    }
    Ok(String::from_utf8(out.stdout)?)
}

/// Run `adacrop` and require failure; returns stderr.
pub fn fails(args: &[&str]) -> Result<String, Box<dyn std::error::Error>> {
    let out = adacrop(args)?;
    if out.status.success() {
        return Err(format!("adacrop {args:?} should have failed").into());
    }
    Ok(String::from_utf8_lossy(&out.stderr).into_owned())
}

/// A path as `&str` for an argument list.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap_or_default()
}
