//! Standard domains with their usual definitions (all in the reward sense).
//!
//! - RiverSwim, CRAAM's 6-state variant (Strehl and Littman): left is deterministic and pays 5
//!   in state 0; right from state 0 stays with 0.7, moves right with 0.3; in the middle it
//!   stays with 0.6, moves right with 0.3 and back with 0.1; in the last state it stays with 0.3
//!   and pays 10,000, or drifts back with 0.7.
//! - Machine replacement (Delage and Mannor), CRAAM's 10-state model: wear states 0..=7, repair
//!   states 8 (expensive) and 9 (cheap); action 0 waits, action 1 repairs.
//! - FrozenLake 4x4 / 8x8 as in gymnasium: actions left, down, right, up; slippery moves go
//!   in the intended or either perpendicular direction with 1/3 each; reward 1 on entering the
//!   goal; holes and the goal absorb with reward 0.
//! - The 5x5 grid world of Sutton and Barto (Example 3.5): actions north, south, east, west;
//!   leaving the grid costs 1 and stays; from A every action jumps to A' with +10, from B to B'
//!   with +5.
//! - An inventory model: stock `x ∈ 0..=capacity`, order `a ∈ 0..=capacity` (capped at the
//!   capacity), demand uniform on `0..=max_demand`, lost sales.

use super::{Mdp, MdpBuilder, ModelError, Sense};

/// CRAAM's RiverSwim with `n ≥ 2` states, uniform initial distribution.
pub fn river_swim(n: usize, gamma: f64) -> Result<Mdp, ModelError> {
    if n < 2 {
        return Err(ModelError::Dimension {
            what: "river-swim states (at least 2)",
            expected: 2,
            got: n,
        });
    }
    let mut b = MdpBuilder::with_capacity(n, 2, Sense::Reward, (n as u64).saturating_mul(5))?;
    for s in 0..n {
        b.add_transition_with_cost(
            s,
            0,
            s.saturating_sub(1),
            1.0,
            if s == 0 { 5.0 } else { 0.0 },
        );
        if s == 0 {
            b.add_transition(0, 1, 0, 0.7);
            b.add_transition(0, 1, 1, 0.3);
        } else if s == n - 1 {
            b.add_transition_with_cost(s, 1, s, 0.3, 10_000.0);
            b.add_transition(s, 1, s - 1, 0.7);
        } else {
            b.add_transition(s, 1, s, 0.6);
            b.add_transition(s, 1, s + 1, 0.3);
            b.add_transition(s, 1, s - 1, 0.1);
        }
    }
    b.gamma(gamma).build()
}

/// CRAAM's machine-replacement model (10 states, 2 actions), uniform initial distribution.
pub fn machine_replacement(gamma: f64) -> Result<Mdp, ModelError> {
    let mut b = MdpBuilder::new(10, 2, Sense::Reward);
    for s in 0..=7usize {
        // Waiting: stay with 0.2 or wear one level further (0.8); level 7 stays broken.
        if s < 7 {
            let r = if s + 1 == 7 { -20.0 } else { 0.0 };
            b.add_transition(s, 0, s, 0.2);
            b.add_transition_with_cost(s, 0, s + 1, 0.8, r);
        } else {
            b.add_transition_with_cost(7, 0, 7, 1.0, -20.0);
        }
        // Repairing: cheap repair (9) with 0.6, expensive (8) with 0.1, or wear on with 0.3.
        let r = if s + 1 >= 7 { -20.0 } else { 0.0 };
        b.add_transition_with_cost(s, 1, (s + 1).min(7), 0.3, r);
        b.add_transition_with_cost(s, 1, 9, 0.6, -2.0);
        b.add_transition_with_cost(s, 1, 8, 0.1, -10.0);
    }
    b.add_transition_with_cost(8, 0, 8, 1.0, -10.0);
    b.add_transition_with_cost(8, 1, 9, 0.6, -2.0);
    b.add_transition_with_cost(8, 1, 8, 0.4, -10.0);
    b.add_transition_with_cost(9, 0, 9, 0.2, -2.0);
    b.add_transition(9, 0, 0, 0.8);
    b.add_transition_with_cost(9, 1, 9, 1.0, -2.0);
    b.gamma(gamma).build()
}

/// gymnasium's FrozenLake maps.
pub const FROZEN_LAKE_4X4: [&str; 4] = ["SFFF", "FHFH", "FFFH", "HFFG"];
/// gymnasium's 8×8 FrozenLake map.
pub const FROZEN_LAKE_8X8: [&str; 8] = [
    "SFFFFFFF", "FFFFFFFF", "FFFHFFFF", "FFFFFHFF", "FFFHFFFF", "FHHFFFHF", "FHFFHFHF", "FFFHFFFG",
];

/// An invalid domain parameter.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DomainError {
    #[error("{domain}: {key}: {message}")]
    /// `domain`: `key`: `message`.
    Parameter {
        /// The domain.
        domain: &'static str,
        /// The parameter (its key in a problem file's `[mdp]` section).
        key: &'static str,
        /// What is wrong, with the value.
        message: String,
    },
    #[error(transparent)]
    /// The generated rows do not make a valid model.
    Model(#[from] ModelError),
}

/// FrozenLake on a map of `S`, `F`, `H`, `G` rows; actions 0 left, 1 down, 2 right, 3 up.
/// The initial distribution is the start cell.
pub fn frozen_lake(map: &[&str], slippery: bool, gamma: f64) -> Result<Mdp, DomainError> {
    let bad = |message: String| DomainError::Parameter {
        domain: "frozen-lake",
        key: "map",
        message,
    };
    let nrow = map.len();
    let ncol = map.first().map_or(0, |r| r.len());
    if nrow == 0 || ncol == 0 || map.iter().any(|r| r.len() != ncol) {
        return Err(bad(
            "the map must be a non-empty rectangle of S/F/H/G".into()
        ));
    }
    let cells: Vec<u8> = map.iter().flat_map(|r| r.bytes()).collect();
    if let Some(c) = cells.iter().find(|c| !b"SFHG".contains(c)) {
        return Err(bad(format!("unknown map letter {:?}", *c as char)));
    }
    let starts: Vec<usize> = (0..cells.len()).filter(|&i| cells[i] == b'S').collect();
    if starts.len() != 1 {
        return Err(bad(format!(
            "the map needs exactly one S, found {}",
            starts.len()
        )));
    }
    let n = nrow * ncol;
    let step = |s: usize, a: usize| -> usize {
        let (mut r, mut c) = (s / ncol, s % ncol);
        match a {
            0 => c = c.saturating_sub(1),
            1 => r = (r + 1).min(nrow - 1),
            2 => c = (c + 1).min(ncol - 1),
            _ => r = r.saturating_sub(1),
        }
        r * ncol + c
    };
    // At most three moves per pair (one where the ice is not slippery).
    let moves = if slippery { 12 } else { 4 };
    let mut b = MdpBuilder::with_capacity(n, 4, Sense::Reward, (n as u64).saturating_mul(moves))?;
    for s in 0..n {
        for a in 0..4 {
            if matches!(cells[s], b'H' | b'G') {
                b.add_transition(s, a, s, 1.0);
                continue;
            }
            let moves: Vec<(f64, usize)> = if slippery {
                [(a + 3) % 4, a, (a + 1) % 4]
                    .iter()
                    .map(|&d| (1.0 / 3.0, step(s, d)))
                    .collect()
            } else {
                vec![(1.0, step(s, a))]
            };
            for (p, t) in moves {
                let r = if cells[t] == b'G' { 1.0 } else { 0.0 };
                b.add_transition_with_cost(s, a, t, p, r);
            }
        }
    }
    let mut rho = vec![0.0; n];
    rho[starts[0]] = 1.0;
    Ok(b.gamma(gamma).initial(rho).build()?)
}

/// Sutton and Barto's 5x5 grid world (Example 3.5), uniform initial distribution. States are
/// row-major (A = 1, A' = 21, B = 3, B' = 13); actions 0 north, 1 south, 2 east, 3 west.
pub fn grid_world(gamma: f64) -> Result<Mdp, ModelError> {
    let mut b = MdpBuilder::new(25, 4, Sense::Reward);
    for s in 0..25 {
        let (r, c) = ((s / 5) as i64, (s % 5) as i64);
        for a in 0..4 {
            if s == 1 {
                b.add_transition_with_cost(s, a, 21, 1.0, 10.0);
                continue;
            }
            if s == 3 {
                b.add_transition_with_cost(s, a, 13, 1.0, 5.0);
                continue;
            }
            let (dr, dc) = [(-1, 0), (1, 0), (0, 1), (0, -1)][a];
            let (nr, nc) = (r + dr, c + dc);
            if (0..5).contains(&nr) && (0..5).contains(&nc) {
                b.add_transition_with_cost(s, a, (nr * 5 + nc) as usize, 1.0, 0.0);
            } else {
                b.add_transition_with_cost(s, a, s, 1.0, -1.0);
            }
        }
    }
    b.gamma(gamma).build()
}

/// Parameters of the inventory model.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Inventory {
    /// Largest stock (states 0..=capacity; orders 0..=capacity), default 10.
    pub capacity: usize,
    /// Demand is uniform on 0..=max_demand, default 4.
    pub max_demand: usize,
    /// Revenue per unit sold, default 2.
    pub price: f64,
    /// Cost per unit ordered, default 1.
    pub unit_cost: f64,
    /// Cost of placing a non-empty order, default 0.5.
    pub fixed_cost: f64,
    /// Cost per unit held at the end of a period, default 0.1.
    pub holding_cost: f64,
}

impl Default for Inventory {
    fn default() -> Self {
        Inventory {
            capacity: 10,
            max_demand: 4,
            price: 2.0,
            unit_cost: 1.0,
            fixed_cost: 0.5,
            holding_cost: 0.1,
        }
    }
}

/// The inventory model: order `a` raises the stock to `y = min(x + a, capacity)` (paying for
/// `y − x` units), demand `D` sells `min(y, D)`, the rest is held. Uniform initial distribution.
pub fn inventory(spec: &Inventory, gamma: f64) -> Result<Mdp, DomainError> {
    let bad = |key: &'static str, message: String| DomainError::Parameter {
        domain: "inventory",
        key,
        message,
    };
    if spec.capacity == 0 {
        return Err(bad(
            "capacity",
            "0: the inventory's capacity must be at least 1".into(),
        ));
    }
    for (key, v) in [
        ("price", spec.price),
        ("unit_cost", spec.unit_cost),
        ("fixed_cost", spec.fixed_cost),
        ("holding_cost", spec.holding_cost),
    ] {
        if !v.is_finite() {
            return Err(bad(key, format!("{v} is not a finite number")));
        }
    }
    let n = spec.capacity.saturating_add(1);
    // Every (stock, order, demand) is one transition as added (repeats merge when built).
    let added = (n as u64)
        .saturating_mul(n as u64)
        .saturating_mul((spec.max_demand as u64).saturating_add(1));
    // Too large: the capacity alone when its pairs are, else the demand's transitions.
    let mut b = MdpBuilder::with_capacity(n, n, Sense::Reward, added).map_err(|e| {
        let pairs = (n as u64).saturating_mul(n as u64);
        let key = if pairs > super::limits::MAX_PAIRS as u64 {
            "capacity"
        } else {
            "max_demand"
        };
        bad(key, e.to_string())
    })?;
    let pd = 1.0 / (spec.max_demand + 1) as f64;
    for x in 0..n {
        for a in 0..n {
            let y = (x + a).min(spec.capacity);
            let order = (y - x) as f64;
            let fixed = if y > x { spec.fixed_cost } else { 0.0 };
            for d in 0..=spec.max_demand {
                let sold = y.min(d);
                let next = y - sold;
                let r = spec.price * sold as f64
                    - spec.unit_cost * order
                    - fixed
                    - spec.holding_cost * next as f64;
                b.add_transition_with_cost(x, a, next, pd, r);
            }
        }
    }
    Ok(b.gamma(gamma).build()?)
}
