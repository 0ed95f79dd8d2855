//! NumPy `.npy` models: a folder with `P.npy` shaped `(S, A, S)` and `c.npy` (costs) or `r.npy`
//! (rewards) shaped `(S, A)` or `(S, A, S)` (costs on transitions), and optionally
//! `available.npy` shaped `(S, A)` (1 where a state offers the action, 0 where not). Little-endian `float64`, `float32`, `int64` or `int32`, C order.

use std::path::Path;

use crate::model::{DenseCost, Mdp, Sense};

/// A `.npy` file that could not be used; names the file.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
}

/// An array read from a `.npy` file.
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

/// Parses the bytes of a `.npy` file.
pub fn read_array(bytes: &[u8], file: &str) -> Result<Array, NpyError> {
    let bad = |message: String| NpyError::File {
        file: file.to_string(),
        message,
    };
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not a .npy file (no \\x93NUMPY magic)".into()));
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated header".into()));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(bad(format!("unsupported .npy version {v}"))),
    };
    let header = std::str::from_utf8(
        bytes
            .get(start..start + hlen)
            .ok_or_else(|| bad("truncated header".into()))?,
    )
    .map_err(|_| bad("header is not text".into()))?;
    let field = |key: &str| -> Option<&str> {
        let i = header.find(&format!("'{key}'"))?;
        let rest = header[i + key.len() + 2..]
            .trim_start()
            .strip_prefix(':')?
            .trim_start();
        Some(rest)
    };
    let descr = field("descr").ok_or_else(|| bad("header has no descr".into()))?;
    let descr = descr
        .trim_start_matches('\'')
        .split('\'')
        .next()
        .unwrap_or("");
    let width = match descr {
        "<f8" | "<i8" => 8,
        "<f4" | "<i4" => 4,
        other => {
            return Err(bad(format!(
                "dtype {other:?} is not supported (use little-endian float64)"
            )))
        }
    };
    if field("fortran_order").is_some_and(|v| v.starts_with("True")) {
        return Err(bad(
            "fortran_order arrays are not supported (save with C order)".into(),
        ));
    }
    let shape_txt = field("shape").ok_or_else(|| bad("header has no shape".into()))?;
    let inner = shape_txt
        .trim_start_matches('(')
        .split(')')
        .next()
        .unwrap_or("");
    let shape: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse()
                .map_err(|_| bad(format!("bad shape {shape_txt:?}")))
        })
        .collect::<Result<_, _>>()?;
    let count: usize = shape.iter().product();
    let body = &bytes[start + hlen..];
    if body.len() < count * width {
        return Err(bad(format!(
            "{} values expected, file holds {}",
            count,
            body.len() / width
        )));
    }
    let data = (0..count)
        .map(|i| {
            let b = &body[i * width..(i + 1) * width];
            match descr {
                "<f8" => f64::from_le_bytes(b.try_into().unwrap()),
                "<i8" => i64::from_le_bytes(b.try_into().unwrap()) as f64,
                "<f4" => f32::from_le_bytes(b.try_into().unwrap()) as f64,
                _ => i32::from_le_bytes(b.try_into().unwrap()) as f64,
            }
        })
        .collect();
    Ok(Array { shape, data })
}

/// The bytes of a `float64` `.npy` file.
pub fn write_array(shape: &[usize], data: &[f64]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape_txt}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Reads `dir/P.npy` and `dir/c.npy` or `dir/r.npy`; uniform initial distribution.
pub fn read_dir(dir: &Path, gamma: f64) -> Result<Mdp, NpyError> {
    let load = |name: &str| -> Result<Option<Array>, NpyError> {
        let path = dir.join(name);
        match std::fs::read(&path) {
            Ok(b) => read_array(&b, &path.display().to_string()).map(Some),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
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
