//! The JSON model: `{"gamma", "initial", "transitions": P[s][a][s'], "cost" | "reward": [s][a]}`.

use serde::{Deserialize, Serialize};

use crate::model::{Mdp, Sense};

/// A model file that could not be used; names the field.
#[derive(Debug, thiserror::Error)]
pub enum JsonModelError {
    #[error("{0}")]
    Syntax(String),
    #[error("field {field}: {message}")]
    Field {
        field: &'static str,
        message: String,
    },
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonModel {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gamma: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    initial: Option<Vec<f64>>,
    transitions: Vec<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    cost: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    reward: Option<Vec<Vec<f64>>>,
}

/// Parses a JSON model; `gamma` and `initial` in the file are used unless given here.
pub fn parse(text: &str, gamma: Option<f64>) -> Result<Mdp, JsonModelError> {
    let m: JsonModel =
        serde_json::from_str(text).map_err(|e| JsonModelError::Syntax(e.to_string()))?;
    let ns = m.transitions.len();
    if ns == 0 {
        return Err(JsonModelError::Field {
            field: "transitions",
            message: "no states".into(),
        });
    }
    let na = m.transitions[0].len();
    let mut p = Vec::with_capacity(ns * na * ns);
    for (s, rows) in m.transitions.iter().enumerate() {
        if rows.len() != na {
            return Err(JsonModelError::Field {
                field: "transitions",
                message: format!("state {s} has {} actions, state 0 has {na}", rows.len()),
            });
        }
        for (a, row) in rows.iter().enumerate() {
            if row.len() != ns {
                return Err(JsonModelError::Field {
                    field: "transitions",
                    message: format!(
                        "row (s={s}, a={a}) has {} entries, expected {ns}",
                        row.len()
                    ),
                });
            }
            p.extend_from_slice(row);
        }
    }
    let (values, sense, field) = match (m.cost, m.reward) {
        (Some(c), None) => (c, Sense::Cost, "cost"),
        (None, Some(r)) => (r, Sense::Reward, "reward"),
        (Some(_), Some(_)) => {
            return Err(JsonModelError::Field {
                field: "cost",
                message: "give either cost or reward, not both".into(),
            })
        }
        (None, None) => {
            return Err(JsonModelError::Field {
                field: "cost",
                message: "missing: give cost or reward as [s][a]".into(),
            })
        }
    };
    if values.len() != ns || values.iter().any(|r| r.len() != na) {
        return Err(JsonModelError::Field {
            field,
            message: format!("must be {ns} rows of {na} numbers"),
        });
    }
    let c: Vec<f64> = values.into_iter().flatten().collect();
    let gamma = gamma.or(m.gamma).ok_or(JsonModelError::Field {
        field: "gamma",
        message: "missing (give it in the model or the problem file)".into(),
    })?;
    let initial = m.initial.unwrap_or_else(|| vec![1.0 / ns as f64; ns]);
    Ok(Mdp::from_dense(ns, na, gamma, initial, &p, &c, sense)?)
}

/// Writes a model as JSON in its own sense.
pub fn write(mdp: &Mdp) -> String {
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let dense = mdp.kernel().to_dense();
    let transitions = (0..ns)
        .map(|s| {
            (0..na)
                .map(|a| dense[(s * na + a) * ns..(s * na + a + 1) * ns].to_vec())
                .collect()
        })
        .collect();
    let values: Vec<Vec<f64>> = (0..ns)
        .map(|s| {
            (0..na)
                .map(|a| mdp.to_model_sense(mdp.cost()[s * na + a]))
                .collect()
        })
        .collect();
    let (cost, reward) = match mdp.sense() {
        Sense::Cost => (Some(values), None),
        Sense::Reward => (None, Some(values)),
    };
    let m = JsonModel {
        gamma: Some(mdp.gamma()),
        initial: Some(mdp.initial().to_vec()),
        transitions,
        cost,
        reward,
    };
    serde_json::to_string_pretty(&m).expect("models serialize")
}
