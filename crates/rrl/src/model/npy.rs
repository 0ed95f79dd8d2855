//! NumPy `.npy` models: a folder with `P.npy` shaped `(S, A, S)` and `c.npy` (costs) or `r.npy`
//! (rewards) shaped `(S, A)` or `(S, A, S)` (costs on transitions), and optionally
//! `available.npy` shaped `(S, A)` (1 where a state offers the action, 0 where not). Any numeric
//! dtype of either byte order, C or Fortran order (read with npyz); written as little-endian
//! `float64` in C order.

use std::path::Path;

use crate::model::{DenseCost, Mdp, Sense};

/// A `.npy` file that could not be used; names the file.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    #[error("{file}: {message}")]
    /// `file`: `message`.
    File {
        /// The file.
        file: String,
        /// What is wrong.
        message: String,
    },
    #[error(transparent)]
    /// The arrays do not make a valid model.
    Model(#[from] crate::model::ModelError),
}

/// An array read from a `.npy` file.
pub struct Array {
    /// The array's shape.
    pub shape: Vec<usize>,
    /// The values, in C order.
    pub data: Vec<f64>,
}

/// Parses the bytes of a `.npy` file (with npyz): any numeric dtype (floats, signed and
/// unsigned integers, booleans) of either byte order, C or Fortran order; the values come
/// back in C order. The declared size is checked against the bytes present before anything
/// is allocated.
pub fn read_array(bytes: &[u8], file: &str) -> Result<Array, NpyError> {
    use npyz::{DType, TypeChar};
    let bad = |message: String| NpyError::File {
        file: file.to_string(),
        message,
    };
    // npyz multiplies the declared dimensions unchecked: a corrupt shape is refused first.
    let dims = declared_shape(bytes).map_err(|m| bad(m.to_string()))?;
    // The strides multiply the dimensions after the first too, zeros or not.
    let strides_fit = dims
        .iter()
        .filter(|&&d| d > 0)
        .try_fold(16u64, |n, &d| n.checked_mul(d))
        .is_some();
    if !strides_fit
        || dims
            .iter()
            .try_fold(1u64, |n, &d| n.checked_mul(d))
            .is_none_or(|n| n > bytes.len() as u64)
    {
        return Err(bad(format!(
            "shape {dims:?} is too large for a file of {} bytes",
            bytes.len()
        )));
    }
    let npy = npyz::NpyFile::new(bytes).map_err(|e| bad(format!("not a valid .npy file: {e}")))?;
    let shape: Vec<usize> = npy
        .shape()
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| bad(format!("dimension {d} is too large"))))
        .collect::<Result<_, _>>()?;
    let ts = match npy.dtype() {
        DType::Plain(ts) => ts,
        other => {
            return Err(bad(format!(
                "dtype {} is not a plain number type",
                other.descr()
            )))
        }
    };
    let width = ts.num_bytes().unwrap_or(0);
    let count = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| bad(format!("shape {shape:?} is too large")))?;
    // The header's length, from the preamble npyz has just read.
    let header_len = match bytes.get(6) {
        Some(1) => 10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize,
        _ => 12 + u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
    };
    let body = bytes.len().saturating_sub(header_len);
    if count.checked_mul(width).is_none_or(|b| b > body) {
        return Err(bad(format!(
            "shape {shape:?} needs {count} values of {width} bytes, the file holds {body} bytes"
        )));
    }
    let fortran = npy.order() == npyz::Order::Fortran;
    let read_err = |e: std::io::Error| bad(format!("reading the values: {e}"));
    macro_rules! values {
        ($t:ty) => {
            npy.into_vec::<$t>()
                .map_err(read_err)?
                .into_iter()
                .map(|x| x as f64)
                .collect::<Vec<f64>>()
        };
    }
    let data = match (ts.type_char(), width) {
        (TypeChar::Float, 8) => npy.into_vec::<f64>().map_err(read_err)?,
        (TypeChar::Float, 4) => values!(f32),
        (TypeChar::Int, 8) => values!(i64),
        (TypeChar::Int, 4) => values!(i32),
        (TypeChar::Int, 2) => values!(i16),
        (TypeChar::Int, 1) => values!(i8),
        (TypeChar::Uint, 8) => values!(u64),
        (TypeChar::Uint, 4) => values!(u32),
        (TypeChar::Uint, 2) => values!(u16),
        (TypeChar::Uint, 1) => values!(u8),
        (TypeChar::Bool, 1) => npy
            .into_vec::<bool>()
            .map_err(read_err)?
            .into_iter()
            .map(|b| f64::from(u8::from(b)))
            .collect(),
        _ => {
            return Err(bad(format!(
                "dtype {ts} is not supported (use float64, float32, an integer type or bool)"
            )))
        }
    };
    let data = if fortran && shape.len() > 1 {
        to_c_order(&data, &shape)
    } else {
        data
    };
    Ok(Array { shape, data })
}

/// The dimensions a `.npy` header declares (`'shape': (a, b, ...)`), read from the header's
/// own bytes (its length from the preamble).
fn declared_shape(bytes: &[u8]) -> Result<Vec<u64>, &'static str> {
    const NOT_NPY: &str = "not a valid .npy file (no \\x93NUMPY preamble)";
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(NOT_NPY);
    }
    let (start, len): (usize, usize) = match bytes[6] {
        1 => (10, u16::from_le_bytes([bytes[8], bytes[9]]) as usize),
        2 | 3 if bytes.len() >= 12 => (
            12,
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
        ),
        _ => return Err("not a valid .npy file (unknown format version)"),
    };
    let header = bytes
        .get(start..start.saturating_add(len))
        .ok_or("the header is longer than the file")?;
    let text = std::str::from_utf8(header).map_err(|_| "the header is not text")?;
    let rest = text
        .find("'shape'")
        .map(|i| &text[i + 7..])
        .ok_or("the header has no 'shape'")?;
    let inner = rest
        .find('(')
        .map(|i| &rest[i + 1..])
        .and_then(|r| r.split(')').next())
        .ok_or("the header's shape is not a tuple")?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<u64>()
                .map_err(|_| "the header's shape is not a tuple of non-negative integers")
        })
        .collect()
}

/// Values stored in Fortran order (first index fastest) rearranged into C order.
fn to_c_order(data: &[f64], shape: &[usize]) -> Vec<f64> {
    let n = shape.len();
    // Fortran strides: the first axis moves by 1.
    let mut fstride = vec![1usize; n];
    for k in 1..n {
        fstride[k] = fstride[k - 1] * shape[k - 1];
    }
    let mut out = Vec::with_capacity(data.len());
    let mut idx = vec![0usize; n];
    for _ in 0..data.len() {
        let f: usize = idx.iter().zip(&fstride).map(|(i, s)| i * s).sum();
        out.push(data[f]);
        // Next C-order index: the last axis fastest.
        for k in (0..n).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    out
}

/// The bytes of a `float64` `.npy` file (C order, little-endian), written by npyz.
pub fn write_array(shape: &[usize], data: &[f64]) -> Vec<u8> {
    use npyz::WriterBuilder;
    let mut out = Vec::with_capacity(128 + 8 * data.len());
    let dims: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&dims)
        .writer(&mut out)
        .begin_nd()
        .expect("writing to memory");
    w.extend(data.iter().copied()).expect("writing to memory");
    w.finish().expect("writing to memory");
    out
}

/// Reads `dir/P.npy` and `dir/c.npy` or `dir/r.npy`; uniform initial distribution.
pub fn read_dir(dir: &Path, gamma: f64) -> Result<Mdp, NpyError> {
    read_files(dir, gamma, |path| match std::fs::read(path) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e),
    })
}

/// [`read_dir`] with the files' bytes from `read(path)` (`None`: no such file), e.g. from
/// memory.
pub fn read_files(
    dir: &Path,
    gamma: f64,
    read: impl Fn(&Path) -> std::io::Result<Option<Vec<u8>>>,
) -> Result<Mdp, NpyError> {
    let load = |name: &str| -> Result<Option<Array>, NpyError> {
        let path = dir.join(name);
        match read(&path) {
            Ok(Some(b)) => read_array(&b, &path.display().to_string()).map(Some),
            Ok(None) => Ok(None),
            Err(e) => Err(NpyError::File {
                file: path.display().to_string(),
                message: e.to_string(),
            }),
        }
    };
    let p = load("P.npy")?.ok_or_else(|| NpyError::File {
        file: dir.join("P.npy").display().to_string(),
        message: "missing (the transitions, shaped (S, A, S))".into(),
    })?;
    let (c, sense, name) = match (load("c.npy")?, load("r.npy")?) {
        (Some(c), None) => (c, Sense::Cost, "c.npy"),
        (None, Some(r)) => (r, Sense::Reward, "r.npy"),
        (Some(_), Some(_)) => {
            return Err(NpyError::File {
                file: dir.display().to_string(),
                message: "holds both c.npy and r.npy; keep one".into(),
            })
        }
        (None, None) => {
            return Err(NpyError::File {
                file: dir.display().to_string(),
                message: "needs c.npy (costs) or r.npy (rewards) shaped (S, A)".into(),
            })
        }
    };
    if p.shape.len() != 3 || p.shape[0] != p.shape[2] {
        return Err(NpyError::File {
            file: dir.join("P.npy").display().to_string(),
            message: format!("shape {:?} is not (S, A, S)", p.shape),
        });
    }
    let (ns, na) = (p.shape[0], p.shape[1]);
    let costs = if c.shape == [ns, na] {
        DenseCost::PerPair(&c.data)
    } else if c.shape == [ns, na, ns] {
        DenseCost::PerTransition(&c.data)
    } else {
        return Err(NpyError::File {
            file: dir.join(name).display().to_string(),
            message: format!(
                "shape {:?}, expected ({ns}, {na}) or ({ns}, {na}, {ns})",
                c.shape
            ),
        });
    };
    let mask = match load("available.npy")? {
        None => None,
        Some(m) => {
            let file = dir.join("available.npy").display().to_string();
            if m.shape != [ns, na] {
                return Err(NpyError::File {
                    file,
                    message: format!("shape {:?}, expected ({ns}, {na})", m.shape),
                });
            }
            if let Some(i) = m.data.iter().position(|&x| x != 0.0 && x != 1.0) {
                return Err(NpyError::File {
                    file,
                    message: format!(
                        "entry (s={}, a={}) is {}, not 0 or 1",
                        i / na,
                        i % na,
                        m.data[i]
                    ),
                });
            }
            Some(m.data.iter().map(|&x| x == 1.0).collect::<Vec<bool>>())
        }
    };
    Ok(Mdp::from_arrays(
        ns,
        na,
        gamma,
        vec![1.0 / ns as f64; ns],
        &p.data,
        costs,
        mask.as_deref(),
        sense,
    )?)
}

/// The files of [`read_dir`] for a model: `(name, bytes)`.
pub fn write_dir(mdp: &Mdp) -> Vec<(&'static str, Vec<u8>)> {
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let (p, c, mask) = mdp.to_dense_arrays();
    let name = match mdp.sense() {
        Sense::Cost => "c.npy",
        Sense::Reward => "r.npy",
    };
    let c_shape: &[usize] = if mdp.transition_cost().is_some() {
        &[ns, na, ns]
    } else {
        &[ns, na]
    };
    let mut files = vec![
        ("P.npy", write_array(&[ns, na, ns], &p)),
        (name, write_array(c_shape, &c)),
    ];
    if let Some(m) = mask {
        let m: Vec<f64> = m.iter().map(|&b| f64::from(u8::from(b))).collect();
        files.push(("available.npy", write_array(&[ns, na], &m)));
    }
    files
}
