//! Tests of the adaptation loop on tiny synthetic targets (gate, stage 1, resume, safety).
