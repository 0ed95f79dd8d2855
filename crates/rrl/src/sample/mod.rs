//! Trajectory sampling and estimators (SPEC §6).
