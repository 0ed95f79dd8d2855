//! The driver loop and the solvers.
