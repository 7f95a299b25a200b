//! adacrop-synth (placeholder, filled in by its issue).
