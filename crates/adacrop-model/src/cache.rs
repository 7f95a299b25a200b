//! (being written: see the model issue).
