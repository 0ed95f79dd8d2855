//! CRAAM CSV models: `idstatefrom,idaction,idstateto,probability,reward`, 0-based, header
//! optional. Every listed row enters the pattern, even one with probability 0 (SPEC §3).

use crate::model::{Mdp, MdpBuilder, ModelError, Sense};

/// A CRAAM file that could not be read; `line` is 1-based.
#[derive(Debug, thiserror::Error)]
pub enum CraamError {
    #[error("line {line}: {message}")]
    /// Line `line`: `message`.
    Parse {
        /// The line (1-based).
        line: usize,
        /// What is wrong.
        message: String,
    },
    #[error("the file has no transitions")]
    /// The file has no transitions.
    Empty,
    #[error(transparent)]
    /// The rows do not make a valid model.
    Model(#[from] ModelError),
}

type Row = (usize, usize, usize, f64, f64);

/// Parses CRAAM CSV text into a reward-sense MDP with the given discount and uniform initial
/// distribution. Large files are parsed in parallel, in chunks of whole lines.
pub fn parse(text: &str, gamma: f64) -> Result<Mdp, CraamError> {
    use rayon::prelude::*;
    // Chunks of about PARSE_CHUNK bytes ending at line ends, with their first line numbers.
    let bytes = text.as_bytes();
    let mut chunks = Vec::new();
    let mut start = 0;
    while start < bytes.len() {
        let mut end = (start + PARSE_CHUNK).min(bytes.len());
        while end < bytes.len() && bytes[end - 1] != b'\n' {
            end += 1;
        }
        chunks.push(&text[start..end]);
        start = end;
    }
    let firsts: Vec<usize> = chunks
        .iter()
        .scan(1, |line, c| {
            let first = *line;
            *line += c.bytes().filter(|&b| b == b'\n').count();
            Some(first)
        })
        .collect();
    let parts: Vec<Result<Vec<Row>, CraamError>> = chunks
        .par_iter()
        .zip(&firsts)
        .map(|(c, &first)| parse_lines(c, first))
        .collect();
    let mut rows: Vec<Row> =
        Vec::with_capacity(parts.iter().map(|p| p.as_ref().map_or(0, Vec::len)).sum());
    for p in parts {
        rows.extend(p?);
    }
    if rows.is_empty() {
        return Err(CraamError::Empty);
    }
    let max_state = rows.iter().map(|r| r.0.max(r.2)).max().unwrap_or(0);
    let max_action = rows.iter().map(|r| r.1).max().unwrap_or(0);
    let (n_states, n_actions) = (max_state.saturating_add(1), max_action.saturating_add(1));
    let built = MdpBuilder::with_capacity(n_states, n_actions, Sense::Reward, rows.len() as u64);
    let mut b = match built {
        Ok(b) => b.gamma(gamma),
        Err(e) => {
            // The sizes come from the largest indices: name the line that holds one.
            let line = text
                .lines()
                .position(|l| {
                    let ids: Vec<Option<usize>> = l
                        .split(',')
                        .take(3)
                        .map(|f| f.trim().parse().ok())
                        .collect();
                    ids.first() == Some(&Some(max_state))
                        || ids.get(2) == Some(&Some(max_state))
                        || ids.get(1) == Some(&Some(max_action))
                })
                .map_or(0, |i| i + 1);
            return Err(CraamError::Parse {
                line,
                message: format!(
                    "largest state index {max_state}, largest action index {max_action}: {e}"
                ),
            });
        }
    };
    // By value: the parsed rows are freed before the model is built.
    for (s, a, t, p, r) in rows {
        b.add_transition_with_cost(s, a, t, p, r);
    }
    Ok(b.build()?)
}

/// Bytes per parallel parsing chunk.
const PARSE_CHUNK: usize = 1 << 20;

/// The rows of `text`, whose first line is line `first` of the file (1-based).
fn parse_lines(text: &str, first: usize) -> Result<Vec<Row>, CraamError> {
    let mut rows = Vec::with_capacity(text.len() / 24);
    for (i, raw) in text.lines().enumerate() {
        let line = first + i;
        let l = raw.trim();
        if l.is_empty() {
            continue;
        }
        let mut fields = [""; 5];
        let mut count = 0;
        for f in l.split(',') {
            if count < 5 {
                fields[count] = f.trim();
            }
            count += 1;
        }
        if line == 1 && fields[..count.min(5)].iter().any(|f| f.starts_with("id")) {
            if l.split(',').any(|f| f.trim() == "idoutcome") {
                return Err(CraamError::Parse {
                    line,
                    message:
                        "column idoutcome: outcome-based (robust) CRAAM files are not supported; \
                              give plain MDP rows idstatefrom,idaction,idstateto,probability,reward"
                            .into(),
                });
            }
            continue;
        }
        if count != 5 {
            return Err(CraamError::Parse {
                line,
                message: format!(
                    "expected 5 fields (idstatefrom,idaction,idstateto,probability,reward), got {count}"
                ),
            });
        }
        let names = ["idstatefrom", "idaction", "idstateto"];
        let mut ids = [0usize; 3];
        for (j, name) in names.iter().enumerate() {
            ids[j] = fields[j].parse().map_err(|_| CraamError::Parse {
                line,
                message: format!(
                    "field {name}: {:?} is not a non-negative integer",
                    fields[j]
                ),
            })?;
        }
        let num = |j: usize, name: &str| -> Result<f64, CraamError> {
            fields[j].parse::<f64>().map_err(|_| CraamError::Parse {
                line,
                message: format!("field {name}: {:?} is not a number", fields[j]),
            })
        };
        rows.push((
            ids[0],
            ids[1],
            ids[2],
            num(3, "probability")?,
            num(4, "reward")?,
        ));
    }
    Ok(rows)
}

/// Writes a model as CRAAM CSV (every pattern entry, rewards in the reward sense; a cost model
/// is written with reward = −cost). Each line carries its own transition's reward where the
/// model has costs on transitions (else the row's reward); actions a state does not offer are
/// left out, so reading the file back gives the same model.
pub fn write(mdp: &Mdp) -> String {
    use std::fmt::Write;
    let mut out = String::from("idstatefrom,idaction,idstateto,probability,reward\n");
    let p = mdp.kernel().pattern();
    let na = mdp.n_actions();
    let tc = mdp.transition_cost().map(|t| t.values());
    for s in 0..mdp.n_states() {
        for a in 0..na {
            if !mdp.is_available(s, a) {
                continue;
            }
            for k in p.row(s, a) {
                let r = -tc.map_or(mdp.cost()[s * na + a], |c| c[k]);
                let v = mdp.kernel().values()[k];
                let _ = writeln!(out, "{s},{a},{},{v:?},{r:?}", p.cols()[k]);
            }
        }
    }
    out
}
