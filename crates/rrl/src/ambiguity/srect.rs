//! The two s-rectangular problems over per-action value curves (Ho, Petrik and Wiesemann's fast
//! robust Bellman updates): each action's worst-case value is a concave piecewise-linear function
//! `q_a(ε_a)` of the budget it receives, given as (slope, length) pieces, and the state shares
//! one budget `Σ_a ε_a ≤ κ`.

/// Per-action pieces: `segs[ptr[a]..ptr[a+1]]`, slopes nonincreasing within an action.
pub(crate) struct Curves<'a> {
    pub segs: &'a [(f64, f64)],
    pub ptr: &'a [usize],
}

impl Curves<'_> {
    fn n(&self) -> usize {
        self.ptr.len() - 1
    }
    fn get(&self, a: usize, j: usize) -> Option<(f64, f64)> {
        let k = self.ptr[a] + j;
        (k < self.ptr[a + 1]).then(|| self.segs[k])
    }
}

/// Nature's allocation for fixed agent weights: `max Σ_a w_a q_a(ε_a)` s.t. `Σ ε_a ≤ κ`, by the
/// greedy on the pieces' weighted slopes (exact for concave pieces). Writes `ε` and returns
/// the gain over the nominal values.
pub(crate) fn allocate(w: &[f64], c: &Curves<'_>, kappa: f64, eps: &mut [f64]) -> f64 {
    let na = c.n();
    eps[..na].fill(0.0);
    let mut cur = vec![(0usize, 0.0f64); na]; // (piece, used length within it)
    let (mut used, mut gain) = (0.0, 0.0);
    while used < kappa {
        let mut best: Option<(usize, f64)> = None;
        for a in 0..na {
            if w[a] <= 0.0 {
                continue;
            }
            if let Some((s, _)) = c.get(a, cur[a].0) {
                let val = w[a] * s;
                if val > 0.0 && best.is_none_or(|(_, b)| val > b) {
                    best = Some((a, val));
                }
            }
        }
        let Some((a, val)) = best else { break };
        let (_, len) = c.get(a, cur[a].0).expect("chosen piece exists");
        let take = (len - cur[a].1).min(kappa - used);
        eps[a] += take;
        used += take;
        gain += val * take;
        if cur[a].1 + take >= len {
            cur[a] = (cur[a].0 + 1, 0.0);
        } else {
            cur[a].1 += take;
        }
    }
    gain
}

/// The agent's robust choice at one state: `min_{π∈Δ} max_{Σε ≤ κ} Σ_a π_a g_a(ε_a)` with
/// `g_a(ε) = base_a + γ q_a(ε)`, equal to `max_ε min_a g_a(ε_a)` (minimax). A homotopy raises
/// the level `u` from `min_a g_a(0)`: every action below `u` spends `g_a⁻¹(u)`, the spending rate
/// is `Σ 1/(γ slope_a)`, and events are an action entering, a piece ending, the budget running
/// out, or an action saturating. At the end `π_a ∝ 1/slope_a` over the actions in play (an
/// action that saturated takes all the weight). Writes `ε` and `π`; `(π, ε)` is a saddle
/// point: every action with budget sits at the level `u`, the others start above it.
pub(crate) fn robust_choice(
    base: &[f64],
    gamma: f64,
    c: &Curves<'_>,
    kappa: f64,
    eps: &mut [f64],
    pi: &mut [f64],
) {
    let na = c.n();
    eps[..na].fill(0.0);
    pi[..na].fill(0.0);
    let mut ord: Vec<usize> = (0..na).collect();
    ord.sort_by(|&i, &j| base[i].total_cmp(&base[j]).then(i.cmp(&j)));
    let mut u = base[ord[0]];
    let mut active: Vec<usize> = Vec::with_capacity(na);
    let mut cur = vec![(0usize, 0.0f64); na];
    let mut next = 0;
    while next < na && base[ord[next]] <= u {
        active.push(ord[next]);
        next += 1;
    }
    let mut used = 0.0;
    let slope = |a: usize, cur: &[(usize, f64)]| c.get(a, cur[a].0).map(|(s, l)| (gamma * s, l));
    let saturated = loop {
        if let Some(&a) = active
            .iter()
            .find(|&&a| slope(a, &cur).is_none_or(|(s, _)| s <= 0.0))
        {
            break Some(a);
        }
        let rate: f64 = active
            .iter()
            .map(|&a| 1.0 / slope(a, &cur).unwrap().0)
            .sum();
        let du_budget = (kappa - used) / rate;
        let du_enter = if next < na {
            base[ord[next]] - u
        } else {
            f64::INFINITY
        };
        let (mut du_piece, mut which) = (f64::INFINITY, usize::MAX);
        for &a in &active {
            let (s, l) = slope(a, &cur).unwrap();
            let d = (l - cur[a].1) * s;
            if d < du_piece {
                du_piece = d;
                which = a;
            }
        }
        let du = du_budget.min(du_enter).min(du_piece).max(0.0);
        for &a in &active {
            let s = slope(a, &cur).unwrap().0;
            let spend = du / s;
            eps[a] += spend;
            cur[a].1 += spend;
        }
        used += du * rate;
        u += du;
        if du == du_budget {
            break None;
        }
        if du == du_piece {
            cur[which] = (cur[which].0 + 1, 0.0);
        } else {
            while next < na && base[ord[next]] <= u {
                active.push(ord[next]);
                next += 1;
            }
        }
    };
    match saturated {
        Some(a) => pi[a] = 1.0,
        None => {
            let total: f64 = active
                .iter()
                .map(|&a| 1.0 / slope(a, &cur).unwrap().0)
                .sum();
            for &a in &active {
                pi[a] = 1.0 / slope(a, &cur).unwrap().0 / total;
            }
        }
    }
}
