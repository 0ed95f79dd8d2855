//! Files on top of the library: problem files (TOML) to and from
//! [`crate::problem::ProblemSpec`], and [`crate::problem::Report`]s as result JSON. Model
//! formats (CRAAM CSV, JSON, NumPy) live with the model, in [`crate::model`].

pub mod problem;
pub mod result;
