//! The JSON model: `{"gamma", "initial", "transitions": P[s][a][s'], "cost" | "reward": [s][a]
//! or [s][a][s'], "available": [s][a]}` (costs on transitions in the 3-index form; `available`
//! marks the actions each state offers, an unavailable one with a row of zeros).

use serde::{Deserialize, Serialize};

use crate::model::{DenseCost, Mdp, Sense};

/// Costs per pair or per transition.
#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum JsonCost {
    PerPair(Vec<Vec<f64>>),
    PerTransition(Vec<Vec<Vec<f64>>>),
}

/// A model file that could not be used; names the field.
#[derive(Debug, thiserror::Error)]
pub enum JsonModelError {
    #[error("{0}")]
    /// ….
    Syntax(String),
    #[error("field {field}: {message}")]
    /// Field `field`: `message`.
    Field {
        /// The field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    #[error(transparent)]
    /// The arrays do not make a valid model.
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
    cost: Option<JsonCost>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    reward: Option<JsonCost>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    available: Option<Vec<Vec<bool>>>,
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
    let shape_error = || JsonModelError::Field {
        field,
        message: format!(
            "must be [s][a] ({ns} rows of {na} numbers) or [s][a][s'] ({ns} × {na} rows of {ns})"
        ),
    };
    let (c, per_transition): (Vec<f64>, bool) = match values {
        JsonCost::PerPair(v) => {
            if v.len() != ns || v.iter().any(|r| r.len() != na) {
                return Err(shape_error());
            }
            (v.into_iter().flatten().collect(), false)
        }
        JsonCost::PerTransition(v) => {
            if v.len() != ns
                || v.iter()
                    .any(|r| r.len() != na || r.iter().any(|x| x.len() != ns))
            {
                return Err(shape_error());
            }
            (v.into_iter().flatten().flatten().collect(), true)
        }
    };
    let mask: Option<Vec<bool>> = match m.available {
        None => None,
        Some(av) => {
            if av.len() != ns || av.iter().any(|r| r.len() != na) {
                return Err(JsonModelError::Field {
                    field: "available",
                    message: format!("must be {ns} rows of {na} booleans"),
                });
            }
            Some(av.into_iter().flatten().collect())
        }
    };
    let gamma = gamma.or(m.gamma).ok_or(JsonModelError::Field {
        field: "gamma",
        message: "missing (give it in the model or the problem file)".into(),
    })?;
    let initial = m.initial.unwrap_or_else(|| vec![1.0 / ns as f64; ns]);
    let costs = if per_transition {
        DenseCost::PerTransition(&c)
    } else {
        DenseCost::PerPair(&c)
    };
    Ok(Mdp::from_arrays(
        ns,
        na,
        gamma,
        initial,
        &p,
        costs,
        mask.as_deref(),
        sense,
    )?)
}

/// Writes a model as JSON in its own sense (costs on transitions as `[s][a][s']`).
pub fn write(mdp: &Mdp) -> String {
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let (dense, costs, mask) = mdp.to_dense_arrays();
    let transitions = dense
        .chunks(ns * na)
        .map(|st| st.chunks(ns).map(<[f64]>::to_vec).collect())
        .collect();
    let values = if mdp.transition_cost().is_some() {
        JsonCost::PerTransition(
            costs
                .chunks(ns * na)
                .map(|st| st.chunks(ns).map(<[f64]>::to_vec).collect())
                .collect(),
        )
    } else {
        JsonCost::PerPair(costs.chunks(na).map(<[f64]>::to_vec).collect())
    };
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
        available: mask.map(|m| m.chunks(na).map(<[bool]>::to_vec).collect()),
    };
    serde_json::to_string_pretty(&m).expect("models serialize")
}
