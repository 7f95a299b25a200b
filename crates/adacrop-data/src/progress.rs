//! A progress-reporting hook that library code calls and the CLI renders (e.g. with indicatif).

/// Receives progress of a long-running library operation. Implementations must be cheap and
/// thread-safe: workers call [`Progress::inc`] from rayon threads.
pub trait Progress: Sync {
    /// Start a phase of `len` steps, described by `message`.
    fn start(&self, len: u64, message: &str);
    /// `n` more steps are done.
    fn inc(&self, n: u64);
    /// A one-line status (e.g. the current loss), shown beside the bar.
    fn status(&self, _status: &str) {}
    /// The phase is over.
    fn finish(&self) {}
}

/// A [`Progress`] that shows nothing (tests, libraries used headless).
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&self, _len: u64, _message: &str) {}
    fn inc(&self, _n: u64) {}
}
