//! Reading and writing models: CRAAM CSV.

pub mod craam;
