//! Two-stage self-supervised adaptation (AdaCropFollow) and its baselines (being written).
