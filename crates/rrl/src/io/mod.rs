//! Reading and writing models (CRAAM CSV, JSON, NumPy), problem files and results.

pub mod craam;
pub mod model_json;
pub mod npy;
pub mod problem;
pub mod result;
